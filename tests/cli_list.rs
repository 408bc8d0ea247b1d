//! The `farl` binary lists plugins from every crate (guards against the linker dropping a plugin
//! crate's `inventory` registrations).

use std::process::Command;

fn farl(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(args)
        .output()
        .expect("farl binary runs")
}

#[test]
fn list_json_has_every_kind() {
    let out = farl(&["list", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("valid JSON");
    for key in ["envs", "critics", "recoveries", "learners", "robots"] {
        let list = v[key]
            .as_array()
            .unwrap_or_else(|| panic!("`{key}` is a list"));
        for item in list {
            assert!(
                item["name"].is_string() && item["summary"].is_string(),
                "{item}"
            );
        }
    }
}

/// Plugins that must be visible from the binary, one or more per plugin crate. A change that
/// registers plugins adds them here.
const EXPECTED: &[(&str, &str)] = &[
    ("envs", "bounded-push"),
    ("envs", "bounded-soccer"),
    ("envs", "fragile-push-wall"),
    ("envs", "obstructed-push"),
    ("envs", "franka-fragile-push-wall"),
    ("envs", "franka-disturbed-push"),
    ("envs", "franka-bounded-soccer"),
    ("robots", "franka"),
    ("robots", "sim-panda"),
    ("learners", "ppo"),
    ("critics", "world-model"),
    ("recoveries", "learned"),
    ("learners", "ppo-lag"),
    ("learners", "p3o"),
    ("learners", "cpo"),
    ("critics", "q-safe"),
    ("recoveries", "mppi"),
];

#[test]
fn binary_lists_plugins_from_every_crate() {
    let out = farl(&["list", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for (kind, name) in EXPECTED {
        let names: Vec<&str> = v[kind]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|i| i["name"].as_str())
            .collect();
        assert!(names.contains(name), "{kind} lacks `{name}`: {names:?}");
    }
}

#[test]
fn unknown_subcommand_is_an_error() {
    let out = farl(&["no-such-command"]);
    assert!(!out.status.success());
}
