//! `examples/custom_critic.rs` end to end at tiny budgets: a critic that needs training, defined
//! and registered outside farl, is trained and calibrated by `farl pretrain` when its config
//! names it, recorded in the manifest, and shields a `farl finetune` run, all through the
//! library's CLI function with no edit to any farl crate.

mod common;

#[path = "../examples/custom_critic.rs"]
#[allow(dead_code)]
mod custom_critic;

use farl::algos::artifacts::Manifest;
use farl::core::registry::PluginKind;

fn farl(args: &[&str]) {
    let mut argv = vec!["farl"];
    argv.extend_from_slice(args);
    farl::cli::run_from(argv.clone()).unwrap_or_else(|e| panic!("{argv:?}: {e:#}"));
}

const EXPERIMENT: &str = r#"
task = "bounded-push"
method = "logistic-farl"

[learner]
name = "ppo"
rollout_steps = 512

[critic]
name = "logistic"

[recovery]
name = "learned"
"#;

#[test]
fn a_downstream_critic_is_pretrained_calibrated_and_shields_finetuning() {
    let dir = tempfile::tempdir().unwrap();
    let path = |p: &str| dir.path().join(p).display().to_string();
    std::fs::create_dir_all(dir.path().join("data")).unwrap();
    let collect = |kind: &str, episodes: &str| {
        farl(&[
            "collect",
            "--task",
            "bounded-push",
            "--kind",
            kind,
            "--episodes",
            episodes,
            "--out",
            &path(&format!("data/{kind}.mcap")),
        ])
    };
    collect("task", "6");
    collect("recovery", "20");
    let pretrain = common::tiny_pretrain(10000, "[[critics]]\nname = \"logistic\"\nsteps = 300");
    std::fs::write(dir.path().join("pretrain.toml"), pretrain).unwrap();
    std::fs::write(dir.path().join("farl.toml"), EXPERIMENT).unwrap();
    farl(&[
        "pretrain",
        "--task",
        "bounded-push",
        "--data",
        &path("data"),
        "--out",
        &path("pre"),
        "--config",
        &path("pretrain.toml"),
    ]);

    // The critic's section: its whole config as trained, and its calibrated ε_safe.
    let manifest = Manifest::load(&dir.path().join("pre")).unwrap();
    assert!(manifest.complete);
    let record = manifest.record(PluginKind::Critic, "logistic").unwrap();
    assert_eq!(record.config["steps"].as_integer(), Some(300));
    assert_eq!(record.config["horizon"].as_integer(), Some(10));
    let eps = record.threshold.expect("calibrated");
    assert!(eps > 0.0 && eps < 1.0, "ε_safe {eps}");
    assert!(record.metrics.get("loss_last").is_some_and(f64::is_finite));
    assert!(dir.path().join("pre/logistic_critic.json").is_file());
    let summary = farl::algos::pretrain::PretrainSummary::load(&dir.path().join("pre")).unwrap();
    let report = summary.critic("logistic").unwrap();
    assert!(report.calibration.fpr <= 0.05);
    assert!(report.heldout.roc_auc.is_some());

    farl(&[
        "finetune",
        "--config",
        &path("farl.toml"),
        "--pretrained",
        &path("pre"),
        "--steps",
        "2048",
        "--envs",
        "4",
        "--eval-episodes",
        "1",
        "--out",
        &path("run"),
    ]);
    let s: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("run/summary.json")).unwrap())
            .unwrap();
    assert_eq!(s["env_steps"], 2048);
    assert!(
        s["interventions"].as_u64().unwrap() > 0,
        "the shield fired: {s}"
    );
    // The run records the critic it used, at its calibrated threshold unless the config set one.
    let cfg = std::fs::read_to_string(dir.path().join("run/config.toml")).unwrap();
    assert!(cfg.contains("name = \"logistic\""), "{cfg}");
}
