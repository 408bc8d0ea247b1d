//! `farl env rollout|render|bench`, `farl collect` and `farl data info` end to end, with tiny
//! budgets.

use std::process::Command;

fn farl(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(args)
        .output()
        .expect("farl binary runs")
}

fn ok(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

#[test]
fn rollout_json_has_the_design_shape() {
    let v = ok(&farl(&[
        "env",
        "rollout",
        "--task",
        "bounded-push",
        "--episodes",
        "2",
        "--json",
    ]));
    for key in [
        "task",
        "policy",
        "episodes",
        "success_rate",
        "failure_episodes",
        "mean_return",
        "normalized_return",
    ] {
        assert!(!v[key].is_null(), "missing {key}: {v}");
    }
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["failure_episodes"], 0);
    let err = farl(&[
        "env",
        "rollout",
        "--task",
        "no-such-task",
        "--episodes",
        "1",
    ]);
    assert!(!err.status.success());
    assert!(String::from_utf8_lossy(&err.stderr).contains("bounded-push"));
}

#[test]
fn bench_json_and_render_png() {
    let v = ok(&farl(&[
        "env",
        "bench",
        "--task",
        "bounded-soccer",
        "--steps",
        "500",
        "--json",
    ]));
    assert_eq!(v["steps"], 500);
    assert!(v["steps_per_sec"].as_f64().unwrap() > 0.0);
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("scene.png");
    let out = farl(&[
        "env",
        "render",
        "--task",
        "franka-disturbed-push",
        "--seed",
        "1",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
}

#[test]
fn collect_then_data_info() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("task.mcap");
    let path = file.to_str().unwrap();
    let out = farl(&[
        "collect",
        "--task",
        "bounded-push",
        "--kind",
        "task",
        "--episodes",
        "2",
        "--out",
        path,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v = ok(&farl(&["data", "info", path, "--json"]));
    assert_eq!(v["task"], "bounded-push");
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["episodes_per_kind"]["task"], 2);
    assert_eq!(v["obs_mean"].as_array().unwrap().len(), 39);
    let bad = farl(&[
        "collect",
        "--task",
        "bounded-push",
        "--kind",
        "nonsense",
        "--out",
        path,
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown demo kind"));
}
