//! `farl robot mock-franka` + `farl robot drive`: ten expert episodes of a Franka twin against the
//! mock, as separate processes talking over loopback (the acceptance run).

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn drive_completes_ten_expert_episodes_against_the_mock() {
    let mut mock = KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_farl"))
            .args([
                "robot",
                "mock-franka",
                "--listen",
                "127.0.0.1:0",
                "--lockstep",
            ])
            .stdout(Stdio::piped())
            .spawn()
            .expect("mock starts"),
    );
    let mut line = String::new();
    BufReader::new(mock.0.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .split_whitespace()
        .find(|w| w.starts_with("127.0.0.1:"))
        .unwrap_or_else(|| panic!("no address in `{line}`"))
        .to_string();
    let out = Command::new(env!("CARGO_BIN_EXE_farl"))
        .args([
            "robot",
            "drive",
            "--robot",
            "franka",
            "--addr",
            &addr,
            "--task",
            "franka-fragile-push-wall",
            "--policy",
            "expert",
            "--episodes",
            "10",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let episodes = stdout.lines().filter(|l| l.starts_with("episode ")).count();
    assert_eq!(episodes, 10, "{stdout}");
    assert!(
        stdout.contains("10 episodes of franka-fragile-push-wall on franka"),
        "{stdout}"
    );
    assert!(stdout.contains("failure episodes 0"), "{stdout}");
    assert!(!stdout.contains("robot error"), "{stdout}");
}

#[test]
fn unknown_robot_and_checkpoint_policy_are_clear_errors() {
    let out = Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(["robot", "drive", "--robot", "no-such-arm"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("unknown robot `no-such-arm`") && err.contains("sim-panda"),
        "{err}"
    );
    let out = Command::new(env!("CARGO_BIN_EXE_farl"))
        .args([
            "robot",
            "drive",
            "--robot",
            "sim-panda",
            "--policy",
            "runs/ckpt",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("--policy `runs/ckpt`") && err.contains("not wired"),
        "{err}"
    );
}
