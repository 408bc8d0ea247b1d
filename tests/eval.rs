//! `farl eval`: a saved policy, pre-trained or fine-tuned, evaluated on fixed seeds with its
//! 95% interval; the same seed gives the same numbers; a folder of another task is refused.

use std::process::Command;

mod common;

fn farl(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(args)
        .output()
        .unwrap()
}

fn eval_json(args: &[&str]) -> serde_json::Value {
    let out = farl(args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn a_saved_policy_is_evaluated_with_its_interval_and_refused_on_another_task() {
    let dir = tempfile::tempdir().unwrap();
    let pre = dir.path().join("pre");
    common::untrained_pretraining(&pre, "bounded-push");
    let pre = pre.display().to_string();
    let args = [
        "eval",
        "--task",
        "bounded-push",
        "--policy",
        &pre,
        "--episodes",
        "4",
        "--json",
    ];
    let mean = eval_json(&args);
    assert_eq!(mean["episodes"], 4);
    assert_eq!(mean["mode"], "mean");
    let ci = mean["normalized_return_ci95"].as_f64().unwrap();
    assert!(ci.is_finite() && ci >= 0.0, "{mean}");
    let rate = mean["success_rate"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&rate));
    assert_eq!(eval_json(&args), mean, "same seed, same numbers");
    let sampled = eval_json(&[&args[..], &["--stochastic"]].concat());
    assert_eq!(sampled["mode"], "sampled");
    assert_ne!(
        sampled["normalized_return"], mean["normalized_return"],
        "sampled actions are not the mean action"
    );

    let out = farl(&["eval", "--task", "fragile-push-wall", "--policy", &pre]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("bounded-push") && err.contains("fragile-push-wall"),
        "{err}"
    );

    // A fine-tuned folder carries its task in config.toml.
    let tuned = dir.path().join("tuned");
    std::fs::create_dir_all(tuned.join("policy")).unwrap();
    std::fs::copy(
        dir.path().join("pre").join("task_actor.ckpt"),
        tuned.join("policy").join("task_actor.ckpt"),
    )
    .unwrap();
    let cfg = "task = \"bounded-push\"\nmethod = \"uni-o4\"\n[learner]\nname = \"ppo\"\n";
    std::fs::write(tuned.join("config.toml"), cfg).unwrap();
    let tuned = tuned.display().to_string();
    let again = eval_json(&[
        "eval",
        "--task",
        "bounded-push",
        "--policy",
        &tuned,
        "--episodes",
        "4",
        "--json",
    ]);
    assert_eq!(again["normalized_return"], mean["normalized_return"]);
    let out = farl(&["eval", "--task", "obstructed-push", "--policy", &tuned]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("fine-tuned on `bounded-push`"), "{err}");
}
