//! `farl robot mock-franka` + `farl robot drive`: ten expert episodes of a Franka twin against the
//! mock, as separate processes talking over loopback.

mod common;

use std::process::Command;

#[test]
fn drive_completes_ten_expert_episodes_against_the_mock() {
    let (_mock, addr) = common::mock_franka();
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
fn a_reflex_while_homing_and_one_in_an_episode_are_recovered_and_the_drive_completes() {
    // Motion 0 is the first homing: a reflex 50 ms in. Motion 1, its retry, homes and runs
    // episode 0, which a second reflex cuts short (a truncated episode, not an error); the next
    // reset recovers the arm again.
    let (_mock, addr) =
        common::mock_franka_with(&["--reflex-in-motion", "0:50", "--reflex-in-motion", "1:3000"]);
    let out = Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(["robot", "drive", "--addr", &addr, "--episodes", "3"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Both reflexes fall in episode 0: its homing retried, then the episode cut short.
    assert!(
        stdout.contains("episode 0: 2 reflex(es) recovered"),
        "{stdout}"
    );
    assert!(!stdout.contains("robot error"), "{stdout}");
    assert!(stdout.contains("episode 2: return"), "{stdout}");
    assert!(
        stdout.contains("interventions 1, reflexes recovered 2"),
        "the cut episode had the scene looked at: {stdout}"
    );
}

/// The mock's report lines until one satisfies `want` (within `secs`); that line.
fn wait_for_line(
    lines: &std::sync::mpsc::Receiver<String>,
    secs: u64,
    want: impl Fn(&str) -> bool,
) -> Option<String> {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(secs);
    while let Some(left) = deadline.checked_duration_since(std::time::Instant::now()) {
        match lines.recv_timeout(left) {
            Ok(l) if want(&l) => return Some(l),
            Ok(_) => {}
            Err(_) => return None,
        }
    }
    None
}

/// The last commanded speed in a mock report line.
fn speed_of(line: &str) -> f64 {
    line.rsplit("last commanded speed ")
        .next()
        .and_then(|t| t.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(f64::NAN)
}

#[cfg(unix)]
#[test]
fn ctrl_c_mid_episode_stops_the_arm_cleanly() {
    let (_mock, addr, lines) = common::mock_franka_watched(&[]);
    let mut drive = common::KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_farl"))
            .args(["robot", "drive", "--addr", &addr, "--episodes", "50"])
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    // The hand is moving in an episode (past homing) before the interrupt.
    let moving = wait_for_line(&lines, 30, |l| {
        l.contains("started 1 finished 0") && speed_of(l) > 0.05
    });
    assert!(moving.is_some(), "the drive never got the hand moving");
    std::thread::sleep(std::time::Duration::from_millis(500));
    // SAFETY: sending a signal to our own child process.
    unsafe { libc::kill(drive.0.id() as libc::pid_t, libc::SIGINT) };
    let status = drive.0.wait().unwrap();
    let mut stdout = String::new();
    std::io::Read::read_to_string(&mut drive.0.stdout.take().unwrap(), &mut stdout).unwrap();
    assert!(!status.success(), "{stdout}");
    assert!(stdout.contains("interrupted in episode"), "{stdout}");
    // On the wire: the motion ramped to zero and finished.
    let stopped = wait_for_line(&lines, 10, |l| {
        l.contains("started 1 finished 1") && speed_of(l) < 1e-3
    });
    assert!(
        stopped.is_some(),
        "the mock never saw the motion end at rest"
    );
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
        err.contains("--policy `runs/ckpt`") && err.contains("pre-trained task policy"),
        "{err}"
    );
}

/// A `farl pretrain`-shaped folder holding an (untrained) task policy for `task`.
fn policy_folder(task: &str) -> tempfile::TempDir {
    use farl::core::Env;
    use farl::models::checkpoint::Checkpoint;
    let dir = tempfile::tempdir().unwrap();
    let spec = farl::envs::FailureBench::by_name(task)
        .unwrap()
        .spec()
        .clone();
    let normalizer = farl::core::ObsNormalizer::identity(spec.obs_dim);
    farl::algos::artifacts::Manifest::new(
        task,
        spec.obs_dim,
        spec.act_dim,
        normalizer.clone(),
        None,
    )
    .save(dir.path())
    .unwrap();
    let cfg =
        farl::models::GaussianPolicyConfig::new(spec.obs_dim, spec.act_dim).normalizer(normalizer);
    farl::models::GaussianPolicy::new(cfg, 7)
        .save(dir.path().join(farl::algos::artifacts::TASK_ACTOR))
        .unwrap();
    dir
}

#[test]
fn drive_runs_a_pretrained_policy_folder_and_refuses_one_for_another_task() {
    let task = "franka-fragile-push-wall";
    let ours = policy_folder(task);
    let drive = |dir: &std::path::Path| {
        Command::new(env!("CARGO_BIN_EXE_farl"))
            .args(["robot", "drive", "--robot", "sim-panda", "--task", task])
            .args(["--episodes", "2", "--policy"])
            .arg(dir)
            .output()
            .unwrap()
    };
    let out = drive(ours.path());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains(&format!("2 episodes of {task}")),
        "{stdout}"
    );

    let other = policy_folder("franka-disturbed-push");
    let out = drive(other.path());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("pre-trained for `franka-disturbed-push`, not `franka-fragile-push-wall`"),
        "{err}"
    );
}
