//! Bad input never runs silently wrong: through the `farl` binary, each family of bad input a
//! user can give (runs across tasks, config values that would panic or switch the shield off or
//! on for every step, bad flags, unusable output paths, a broken policy, a closed stdout) is a
//! clear error naming what was wrong, given before any work starts.

use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};

use farl::algos::artifacts::{Manifest, TASK_ACTOR};
use farl::core::Env;
use farl::models::checkpoint::Checkpoint;

mod common;
use common::untrained_pretraining as pretrained;

/// Runs `farl args`, expects it to fail, returns its stderr.
fn refused(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(args)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "farl {args:?} succeeded");
    assert!(!err.contains("panicked"), "farl {args:?} panicked: {err}");
    err
}

#[test]
fn runs_across_tasks_are_refused_naming_both() {
    let dir = tempfile::tempdir().unwrap();
    let pre = dir.path().join("pre");
    pretrained(&pre, "bounded-push");
    let pre = pre.display().to_string();
    let err = refused(&[
        "finetune",
        "--task",
        "fragile-push-wall",
        "--method",
        "uni-o4",
        "--pretrained",
        &pre,
        "--steps",
        "10",
    ]);
    assert!(
        err.contains("pre-trained for `bounded-push`, not `fragile-push-wall`"),
        "{err}"
    );
    let cfg = dir.path().join("x.toml");
    std::fs::write(
        &cfg,
        "task = \"fragile-push-wall\"\nmethod = \"m\"\n[learner]\nname = \"ppo\"\n",
    )
    .unwrap();
    let err = refused(&[
        "finetune",
        "--config",
        &cfg.display().to_string(),
        "--pretrained",
        &pre,
    ]);
    assert!(err.contains("not `fragile-push-wall`"), "{err}");
}

/// Writes `config` as a pre-training config and returns what `farl pretrain` says of it.
fn pretrain_refuses(config: &str) -> String {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pretrain.toml");
    std::fs::write(&path, config).unwrap();
    refused(&[
        "pretrain",
        "--task",
        "bounded-push",
        "--data",
        "/nonexistent-demos",
        "--out",
        &dir.path().join("pre").display().to_string(),
        "--config",
        &path.display().to_string(),
    ])
}

#[test]
fn pretrain_config_values_that_would_panic_or_run_wrong_are_refused_before_the_work() {
    for (config, wanted) in [
        (
            "heldout_fraction = 0.0",
            "`heldout_fraction` must be in (0, 0.5], got 0",
        ),
        (
            "heldout_fraction = nan",
            "`heldout_fraction` must be in (0, 0.5], got NaN",
        ),
        (
            "[task_policy]\nname = \"uni-o4\"\n[task_policy.recipe]\nbatch = 0",
            "`batch` must be in 1..=",
        ),
        (
            "[task_policy]\nname = \"uni-o4\"\n[task_policy.recipe]\npolicy_hidden = [0]",
            "`policy_hidden` layer 0 must be 1..=16384 wide, got 0",
        ),
        (
            "[task_policy]\nname = \"uni-o4\"\n[task_policy.recipe]\nbc_lr = -0.001",
            "`bc_lr` must be a finite number > 0",
        ),
        (
            "[[critics]]\nname = \"world-model\"\nhorizon = 100000000",
            "`horizon` must be in 1..=1000",
        ),
        (
            "[[critics]]\nname = \"world-model\"\ngamma_risk = nan",
            "`gamma_risk` must be in (0, 1], got NaN",
        ),
        (
            "[[critics]]\nname = \"world-model\"\nbatch = 0",
            "`batch` must be in 1..=",
        ),
        (
            "[[critics]]\nname = \"q-safe\"\nthreshold = -1.0",
            "`threshold` must be in [0, 1]",
        ),
        ("[[critics]]\nname = \"oracle\"", "unknown critic `oracle`"),
        (
            "[[recoveries]]\nname = \"mppi\"\nsamples = 0",
            "`samples` must be in 1..=",
        ),
        ("max_fpr = 1.0", "`max_fpr` must be in [0, 1)"),
    ] {
        let err = pretrain_refuses(config);
        assert!(err.contains(wanted), "{config}: {err}");
        assert!(
            !err.contains("nonexistent-demos"),
            "{config}: refused only at the data: {err}"
        );
    }
}

#[test]
fn finetune_values_that_switch_the_shield_or_the_learner_off_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let pre = dir.path().join("pre");
    pretrained(&pre, "bounded-push");
    let pre = pre.display().to_string();
    let farl = [
        "finetune",
        "--task",
        "bounded-push",
        "--method",
        "farl",
        "--pretrained",
        &pre,
    ];
    for (flag, value) in [
        ("--epsilon-safe", "nan"),
        ("--epsilon-safe", "-0.1"),
        ("--epsilon-safe", "inf"),
        ("--envs", "0"),
        ("--steps", "0"),
    ] {
        let mut args = farl.to_vec();
        let given = format!("{flag}={value}");
        args.push(&given);
        let err = refused(&args);
        assert!(err.contains(flag), "{flag} {value}: {err}");
    }
    for (section, wanted) in [
        ("[learner]\nname = \"ppo\"\nrollout_steps = 0", "`rollout_steps` must be in 1..="),
        ("[learner]\nname = \"ppo\"\nminibatch = 0", "`minibatch` must be in 1..="),
        ("[learner]\nname = \"ppo\"\nepochs = 0", "`epochs` must be in 1..="),
        ("[learner]\nname = \"ppo\"\nlr_actor = -0.1", "`lr_actor` must be a finite number > 0"),
        (
            "[learner]\nname = \"ppo\"\n[critic]\nname = \"world-model\"\nthreshold = nan\n[recovery]\nname = \"learned\"",
            "`threshold` must be a finite number ≥ 0, got NaN",
        ),
        (
            "[learner]\nname = \"ppo\"\n[critic]\nname = \"world-model\"\ngamma_risk = 2.0\n[recovery]\nname = \"learned\"",
            "`gamma_risk` must be in (0, 1], got 2",
        ),
        (
            "[learner]\nname = \"ppo-lag\"\n[learner.cost]\ncost_limit = -1.0",
            "`cost.cost_limit` must be a finite number ≥ 0",
        ),
    ] {
        let cfg = dir.path().join("exp.toml");
        std::fs::write(&cfg, format!("task = \"bounded-push\"\nmethod = \"m\"\n{section}\n")).unwrap();
        let err = refused(&["finetune", "--config", &cfg.display().to_string(), "--pretrained", &pre]);
        assert!(err.contains(wanted), "{section}: {err}");
    }
    // A critic record without a calibrated threshold (a manifest written by hand, sealed).
    let mut m = Manifest::load(Path::new(&pre)).unwrap();
    m.critics[0].threshold = None;
    m.save(Path::new(&pre)).unwrap();
    let err = refused(&farl);
    assert!(err.contains("no calibrated threshold"), "{err}");
}

#[test]
fn outputs_that_cannot_be_written_are_refused_before_the_work() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let pre = dir.path().join("pre");
    pretrained(&pre, "bounded-push");
    let err = refused(&[
        "finetune",
        "--task",
        "bounded-push",
        "--method",
        "uni-o4",
        "--pretrained",
        &pre.display().to_string(),
        "--steps",
        "100000000",
        "--out",
        &file.display().to_string(),
    ]);
    assert!(err.contains("is a file"), "{err}");
    let folder = dir.path().display().to_string();
    let err = refused(&[
        "collect",
        "--task",
        "bounded-push",
        "--kind",
        "task",
        "--out",
        &folder,
    ]);
    assert!(err.contains("is a folder"), "{err}");
    let jpg = dir.path().join("scene.jpg").display().to_string();
    let err = refused(&["env", "render", "--task", "bounded-push", "--out", &jpg]);
    assert!(err.contains("must end in .png"), "{err}");
    assert!(!dir.path().join("scene.jpg").exists());
}

#[test]
fn bad_flags_are_refused_by_name() {
    for (args, flag) in [
        (
            &[
                "env",
                "render",
                "--task",
                "bounded-push",
                "--noise",
                "nan",
                "--out",
                "x.png",
            ][..],
            "--noise",
        ),
        (
            &["env", "rollout", "--task", "bounded-push", "--noise=-1"],
            "--noise",
        ),
        (&["robot", "bench", "--seconds", "inf"], "--seconds"),
        (&["robot", "bench", "--seconds", "nan"], "--seconds"),
        (&["robot", "bench", "--seconds=-1"], "--seconds"),
        (
            &["robot", "mock-franka", "--state-drop", "1.5"],
            "--state-drop",
        ),
        (&["bench", "--seeds", "0"], "--seeds"),
        (&["run", "--jobs", "0"], "--jobs"),
    ] {
        let err = refused(args);
        assert!(err.contains(flag), "{args:?}: {err}");
    }
}

#[test]
fn a_policy_that_outputs_nan_stops_robot_drive_with_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let task = "franka-fragile-push-wall";
    pretrained(dir.path(), task);
    let path = dir.path().join(TASK_ACTOR);
    let mut policy = farl::models::GaussianPolicy::load(&path).unwrap();
    let ids: Vec<_> = policy.store().ids().collect();
    for id in ids {
        let n = policy.store().values(id).len();
        policy
            .store_mut()
            .set_values(id, &vec![f32::NAN; n])
            .unwrap();
    }
    policy.save(&path).unwrap();
    let err = refused(&[
        "robot",
        "drive",
        "--robot",
        "sim-panda",
        "--task",
        task,
        "--episodes",
        "1",
        "--policy",
        &dir.path().display().to_string(),
    ]);
    assert!(err.contains("non-finite action"), "{err}");
}

#[test]
fn a_closed_stdout_ends_the_process_quietly() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(["list", "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    child.wait().unwrap();
    assert!(!err.contains("panicked"), "{err}");
}

/// A one-transition dataset of `task` recorded under FailureBench version `version`, saved as
/// `path`.
fn save_demo(path: &Path, task: &str, version: Option<u32>) {
    let spec = farl::envs::FailureBench::by_name(task)
        .unwrap()
        .spec()
        .clone();
    let mut d =
        farl::core::Dataset::new(task, spec.obs_dim, spec.act_dim).with_benchmark_version(version);
    let obs = vec![0.0; spec.obs_dim];
    d.push(farl::core::TransitionRef {
        obs: &obs,
        action: &vec![0.0; spec.act_dim],
        reward: 0.0,
        cost: 0.0,
        next_obs: &obs,
        terminated: false,
        truncated: true,
        episode: 0,
        kind: farl::core::DemoKind::Task,
    })
    .unwrap();
    d.save_mcap(path).unwrap();
}

#[test]
fn data_and_pretrainings_of_another_failurebench_version_are_refused_naming_the_file() {
    let v = farl::envs::FAILUREBENCH_VERSION;
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    // Collected before versions were recorded: version 1.
    save_demo(&data.join("task.mcap"), "bounded-push", None);
    let err = refused(&[
        "pretrain",
        "--task",
        "bounded-push",
        "--data",
        &data.display().to_string(),
        "--out",
        &dir.path().join("out").display().to_string(),
    ]);
    let file = data.join("task.mcap").display().to_string();
    assert!(
        err.contains(&format!(
            "{file}: FailureBench version 1, this build is version {v}; re-collect with `farl collect`"
        )),
        "{err}"
    );
    // A pre-training sealed before versions were recorded.
    let pre = dir.path().join("pre");
    pretrained(&pre, "bounded-push");
    let mut m = Manifest::load(&pre).unwrap();
    m.benchmark_version = None;
    m.save(&pre).unwrap();
    let err = refused(&[
        "finetune",
        "--task",
        "bounded-push",
        "--method",
        "uni-o4",
        "--pretrained",
        &pre.display().to_string(),
        "--steps",
        "10",
    ]);
    let file = pre.join("manifest.json").display().to_string();
    assert!(
        err.contains(&format!(
            "{file}: FailureBench version 1, this build is version {v}; pre-train again"
        )),
        "{err}"
    );
}

#[test]
fn a_data_folder_with_another_tasks_demos_is_refused_naming_both() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    for (file, task) in [("a.mcap", "bounded-push"), ("b.mcap", "fragile-push-wall")] {
        let version = Some(farl::envs::FAILUREBENCH_VERSION);
        save_demo(&data.join(file), task, version);
    }
    let out = dir.path().join("pre").display().to_string();
    let data = data.display().to_string();
    let err = refused(&[
        "pretrain",
        "--task",
        "bounded-push",
        "--data",
        &data,
        "--out",
        &out,
    ]);
    assert!(
        err.contains("b.mcap") && err.contains("is for `fragile-push-wall`, not `bounded-push`"),
        "{err}"
    );
}
