//! The CI bench: the whole pipeline on one task with two methods at tiny budgets, for real
//! (farl-envs demos, farl-algos pre-training and fine-tuning), then the report files parse. The
//! budgets are far too small for the numbers to mean anything; this checks the wiring end to end.

use farl::bench::pipeline::{run, Only, Plan, ProfileSettings};
use farl::bench::results::read_runs;
use farl::bench::stages::FailureBenchStages;

#[test]
fn tiny_bench_end_to_end() {
    farl::link_all();
    let dir = tempfile::tempdir().unwrap();
    let plan = Plan {
        tasks: vec!["bounded-push".into()],
        methods: vec!["farl".into(), "uni-o4".into()],
        seeds: vec![0],
        settings: ProfileSettings::smoke(),
        jobs: 2,
        only: Only::All,
    };
    let summary = run(dir.path(), &plan, &FailureBenchStages, false).unwrap();
    assert_eq!(summary.ran.len(), 2 + 2, "{summary:?}");

    let runs = read_runs(dir.path()).unwrap();
    assert_eq!(runs.len(), 2);
    for r in &runs {
        assert!(r.env_steps >= 2_048, "{}: {} steps", r.method, r.env_steps);
        assert!(r.episodes > 0 && r.failure_episodes <= r.episodes);
        assert_eq!(r.curve.len() as u64, r.episodes);
        assert!(r.expert_return > 0.0);
    }
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("results.json")).unwrap()).unwrap();
    for m in ["farl", "uni-o4"] {
        let fe = &v["tasks"]["bounded-push"]["methods"][m]["failure_episodes"];
        assert_eq!(fe.as_array().map(Vec::len), Some(1), "{m}: {fe}");
    }
    let report = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(report.contains("## Failure episodes during fine-tuning: FARL vs Uni-O4"));
    assert!(report.contains("| Bounded Push |"), "{report}");
    for f in [
        "failure-episodes",
        "normalized-return",
        "curves-bounded-push",
    ] {
        let bytes = std::fs::read(dir.path().join(format!("figures/{f}.png"))).unwrap();
        assert_eq!(&bytes[..4], b"\x89PNG", "{f}");
    }
    // The cells wrote the fine-tuning metrics next to their result.
    assert!(dir
        .path()
        .join("runs/bounded-push/farl/seed-0/metrics.mcap")
        .is_file());

    // The handed-over task policy does not read the previous action's echo in the observation.
    let actor = farl::algos::artifacts::load_task_policy(
        &dir.path().join("work/bounded-push/pretrain"),
        "bounded-push",
    )
    .unwrap();
    let act = |obs: &[f32]| {
        let mut a = vec![0.0f32; 4];
        let mut rng = farl::core::rng::rng_from_seed(0);
        farl::core::Policy::act(&actor, obs, farl::core::ActMode::Mean, &mut rng, &mut a).unwrap();
        a
    };
    let task = farl::envs::Task::BoundedPush;
    let mut env = farl::envs::FailureBench::new(task, farl::envs::TaskConfig::default());
    let mut obs = vec![0.0f32; 39];
    farl::core::Env::reset(&mut env, 3, &mut obs).unwrap();
    let base = act(&obs);
    let mut echo_moved = obs.clone();
    for d in farl::envs::action_echo_dims(task) {
        echo_moved[d] += 0.05;
    }
    let diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    };
    assert!(diff(&act(&echo_moved), &base) < 1e-5);
    let mut hand_moved = obs.clone();
    for v in &mut hand_moved[..3] {
        *v += 0.05;
    }
    assert!(
        diff(&act(&hand_moved), &base) > 1e-4,
        "the policy reads the hand itself"
    );

    // Resuming a finished folder does nothing.
    let again = run(dir.path(), &plan, &FailureBenchStages, false).unwrap();
    assert!(
        again.ran.is_empty() && again.skipped.len() == 4,
        "{again:?}"
    );

    // A pre-training that reuses the task policy still reports what its hand-over cost: the
    // manifest's record of it (here one with known numbers) comes back in the summary.
    let pre = dir.path().join("work/bounded-push/pretrain");
    let first = farl::algos::pretrain::PretrainSummary::load(&pre).unwrap();
    let manifest = farl::algos::artifacts::Manifest::load(&pre).unwrap();
    assert!(manifest.complete);
    let names = |r: &[farl::algos::artifacts::ComponentRecord]| -> Vec<String> {
        r.iter().map(|c| c.name.clone()).collect()
    };
    assert_eq!(names(&manifest.critics), ["world-model", "q-safe"]);
    assert_eq!(names(&manifest.recoveries), ["learned", "mppi"]);
    let record = manifest
        .task_policy
        .as_ref()
        .expect("the task policy's record");
    let mut written = farl::algos::pretrain::RealInteraction::default();
    written.add_metrics(&record.metrics);
    assert!(written.episodes > 0, "the hand-over evaluated its members");
    assert_eq!(first.handover_interaction, written);
    // Each critic is calibrated: its threshold is recorded and its AUC comes with its bootstrap
    // interval over the held-out episodes.
    for (c, r) in first.critics.iter().zip(&manifest.critics) {
        assert_eq!(r.threshold, Some(c.calibration.threshold), "{}", c.name);
        assert!(
            c.calibration.fpr <= plan.settings.pretrain.max_fpr,
            "{}",
            c.name
        );
    }
    let wm = first.critic("world-model").expect("the world-model critic");
    let auc = wm
        .heldout
        .roc_auc
        .expect("held-out failures to judge the critic on");
    let [lo, hi] = wm.heldout.roc_auc_ci95.expect("an interval beside the AUC");
    // (The tiny run holds out so few episodes that the interval may be a point.)
    assert!(lo <= auc && auc <= hi, "{lo} ≤ {auc} ≤ {hi}");
    assert!(wm.heldout.failures > 0);
    // And again on failures collected afresh only to judge it, kept beside the others.
    let f = wm.fresh.expect("fresh failures to judge the critic on");
    let fresh = f.roc_auc.expect("fresh failures in both classes");
    let [flo, fhi] = f.roc_auc_ci95.expect("their interval");
    assert!(flo <= fresh && fresh <= fhi && f.failures > 0);
    assert!(pre
        .join(farl::algos::pretrain::CRITIC_EVAL_FAILURES)
        .exists());
    // Every run file carries what its pre-training spent and achieved, and the report shows it.
    for r in &runs {
        let q = r.pretrain_quality.expect("the pre-training's numbers");
        assert_eq!(q.critic_roc_auc, Some(auc), "{}", r.method);
        assert_eq!(q.critic_roc_auc_ci95, Some([lo, hi]));
        assert_eq!(q.policy_normalized_return, first.policy_normalized_return);
    }
    assert!(
        report.contains("## Pre-training")
            && report.contains(&format!("{auc:.3} ({lo:.3}–{hi:.3})")),
        "{report}"
    );
    for r in &runs {
        assert_eq!(
            r.pretrain_interaction, first.handover_interaction,
            "{}",
            r.method
        );
    }
    assert!(
        report.contains("## Real interaction before fine-tuning"),
        "{report}"
    );

    // A bench cell re-run from the command its run file records gives the same run file.
    for r in &runs {
        let out = tempfile::tempdir().unwrap();
        let args = &r.command[1..];
        assert_eq!(r.command[..2], ["farl", "finetune"], "{:?}", r.command);
        let status = std::process::Command::new(env!("CARGO_BIN_EXE_farl"))
            .args(args)
            .arg("--out")
            .arg(out.path())
            .arg("--json")
            .output()
            .unwrap();
        assert!(
            status.status.success(),
            "{}",
            String::from_utf8_lossy(&status.stderr)
        );
        let again = farl::bench::RunResult::read(&out.path().join("result.json")).unwrap();
        let same = |mut x: farl::bench::RunResult| {
            x.wall_time_s = 0.0;
            x
        };
        assert_eq!(same(again), same(r.clone()), "{}", r.method);
    }

    let known = farl::algos::pretrain::RealInteraction {
        episodes: 7,
        steps: 700,
        failure_episodes: 3,
    };
    let resume = || {
        farl::algos::pretrain::pretrain(
            "bounded-push",
            &dir.path().join("work/bounded-push/demos"),
            &pre,
            &plan.settings.pretrain,
            1,
            &mut |_| {},
        )
    };
    let mut edited = manifest.clone();
    let rec = edited.task_policy.as_mut().unwrap();
    rec.metrics = farl::core::Metrics::new();
    known.record(&mut rec.metrics);
    edited.save(&pre).unwrap();
    assert_eq!(resume().unwrap().handover_interaction, known);
    std::fs::write(pre.join("manifest.json"), b"{ not json").unwrap();
    let err = resume().unwrap_err().to_string();
    assert!(err.contains("manifest.json"), "{err}");
}
