//! Teleoperated demonstrations on an arm, end to end against `farl robot mock-franka`: the
//! scripted device records task, recovery and failure demos of a Franka twin through the `robot`
//! env (two processes over loopback), `farl data info` shows how they were recorded, and
//! `farl pretrain` trains on them.

mod common;

use std::process::Command;

use common::farl;

const TASK: &str = "franka-fragile-push-wall";

fn robot_toml(addr: &str) -> String {
    let env = common::robot_env_section(TASK, addr);
    format!(
        r#"
task = "{TASK}"
method = "farl"

{env}
[learner]
name = "ppo"
"#
    )
}

#[test]
fn scripted_teleop_records_every_kind_on_the_mock_and_pretrain_takes_them() {
    let dir = tempfile::tempdir().unwrap();
    let path = |p: &str| dir.path().join(p).display().to_string();
    std::fs::create_dir_all(dir.path().join("data")).unwrap();
    let (_mock, addr) = common::mock_franka();
    std::fs::write(dir.path().join("robot.toml"), robot_toml(&addr)).unwrap();
    for (kind, episodes) in [("task", "3"), ("recovery", "6"), ("failure", "10")] {
        let out = farl(&[
            "collect",
            "--config",
            &path("robot.toml"),
            "--kind",
            kind,
            "--teleop",
            "scripted",
            "--episodes",
            episodes,
            "--out",
            &path(&format!("data/{kind}.mcap")),
        ]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(&format!("kept {episodes} episodes")),
            "{kind}: {err}"
        );
    }

    let info = farl(&["data", "info", &path("data/failure.mcap")]);
    let info = String::from_utf8_lossy(&info.stdout);
    for wanted in [
        "task franka-fragile-push-wall",
        "recorded teleop           scripted",
        "recorded env              robot",
        "recorded robot.name       franka",
        &format!("recorded robot.addr       {addr}"),
        "    failure         10",
        "recorded labels           0:",
    ] {
        assert!(info.contains(wanted), "`{wanted}` in\n{info}");
    }
    let failures = farl_core::Dataset::load_mcap(dir.path().join("data/failure.mcap")).unwrap();
    assert!(
        failures.stats().failure_episodes > 0,
        "the explorer drove into failures on the arm"
    );

    let pretrain = common::tiny_pretrain(1000, "[[critics]]\nname = \"world-model\"\nsteps = 20");
    std::fs::write(dir.path().join("pretrain.toml"), pretrain).unwrap();
    let out = farl(&[
        "pretrain",
        "--task",
        TASK,
        "--data",
        &path("data"),
        "--out",
        &path("pre"),
        "--config",
        &path("pretrain.toml"),
    ]);
    let log =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(
        !log.contains("failure demos: pre-trained policy"),
        "the recorded failure demos were used, none collected:\n{log}"
    );
    let manifest = farl::algos::artifacts::Manifest::load(&dir.path().join("pre")).unwrap();
    assert!(manifest.complete);

    // A device that does not exist is refused before the arm is touched.
    let out = Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(["collect", "--config", &path("robot.toml"), "--kind", "task"])
        .args(["--teleop", "joystick", "--out", &path("x.mcap")])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("unknown teleop device `joystick`"),
        "{err}"
    );
}
