//! FARL on an arm through the same code path as in simulation: `farl finetune --config` with the
//! `robot` env against `farl robot mock-franka` (two processes over loopback) runs a tiny
//! shielded fine-tune of a Franka twin to the end.

mod common;

use std::process::Command;

use common::farl;

const TASK: &str = "franka-fragile-push-wall";

/// An experiment on the arm at `addr`; ε_safe 0 makes the shield take over on every step, so the
/// run exercises the recovery's path on the arm too.
fn robot_toml(addr: &str) -> String {
    let env = common::robot_env_section(TASK, addr);
    format!(
        r#"
task = "{TASK}"
method = "farl"

{env}
[learner]
name = "ppo"
rollout_steps = 64
minibatch = 32
epochs = 2

[critic]
name = "world-model"
threshold = 0.0

[recovery]
name = "learned"
"#
    )
}

#[test]
fn a_shielded_finetune_runs_on_the_mock_franka_to_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let path = |p: &str| dir.path().join(p).display().to_string();
    std::fs::create_dir_all(dir.path().join("data")).unwrap();
    for (kind, episodes) in [("task", "4"), ("recovery", "10")] {
        let file = path(&format!("data/{kind}.mcap"));
        farl(&[
            "collect",
            "--task",
            TASK,
            "--kind",
            kind,
            "--episodes",
            episodes,
            "--out",
            &file,
        ]);
    }
    let pretrain = common::tiny_pretrain(1500, "[[critics]]\nname = \"world-model\"\nsteps = 20");
    std::fs::write(dir.path().join("pretrain.toml"), pretrain).unwrap();
    farl(&[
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

    let (_mock, addr, mock_lines) = common::mock_franka_watched(&[]);
    std::fs::write(dir.path().join("robot.toml"), robot_toml(&addr)).unwrap();

    // Evaluation episodes need a second arm: refused before any work, with what to do.
    let refused = Command::new(env!("CARGO_BIN_EXE_farl"))
        .args([
            "finetune",
            "--config",
            &path("robot.toml"),
            "--pretrained",
            &path("pre"),
        ])
        .args(["--steps", "250", "--eval-episodes", "2"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && err.contains("--eval-episodes 0"),
        "{err}"
    );

    let out = farl(&[
        "finetune",
        "--config",
        &path("robot.toml"),
        "--pretrained",
        &path("pre"),
        "--steps",
        "250",
        "--out",
        &path("run"),
        "--json",
    ]);
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["env_steps"], 250, "{s}");
    assert!(s["episodes"].as_u64().unwrap() >= 2, "{s}");
    assert_eq!(s["interventions"], 250, "the shield drove every step: {s}");
    let csv = std::fs::read_to_string(dir.path().join("run/episodes.csv")).unwrap();
    assert_eq!(
        csv.lines().count() as u64,
        1 + s["episodes"].as_u64().unwrap()
    );
    assert!(dir.path().join("run/policy/task_actor.ckpt").is_file());
    // A session with a reflex while homing and one in an episode goes on to its budget.
    let (_faulty, faulty_addr) =
        common::mock_franka_with(&["--reflex-in-motion", "0:50", "--reflex-in-motion", "1:3000"]);
    std::fs::write(dir.path().join("faulty.toml"), robot_toml(&faulty_addr)).unwrap();
    let out = farl(&[
        "finetune",
        "--config",
        &path("faulty.toml"),
        "--pretrained",
        &path("pre"),
        "--episodes",
        "3",
        "--steps",
        "10000",
        "--eval-episodes",
        "0",
        "--json",
    ]);
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["episodes"], 3, "{s}");

    interrupted_session_is_written_and_stops_the_arm(
        &path("robot.toml"),
        &path("pre"),
        &path("run2"),
        &mock_lines,
    );
    killed_session_resumes_after_its_last_episode(&path("robot.toml"), &path("pre"), &path("run3"));
}

/// The episodes a session saved in `out` holds, as `(return, length)` rows (none before its
/// first save).
fn saved_episodes(out: &str) -> Vec<(f64, u64)> {
    let Ok(bytes) = std::fs::read(std::path::Path::new(out).join("session/state.json")) else {
        return Vec::new();
    };
    let state: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
    state["run"]["report"]["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| (e["ret"].as_f64().unwrap(), e["length"].as_u64().unwrap()))
        .collect()
}

/// `(return, length)` of each row of a written run's `episodes.csv`.
fn written_episodes(out: &str) -> Vec<(f64, u64)> {
    let csv = std::fs::read_to_string(std::path::Path::new(out).join("episodes.csv")).unwrap();
    csv.lines()
        .skip(1)
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            (c[3].parse().unwrap(), c[5].parse().unwrap())
        })
        .collect()
}

/// `kill -9` after some episodes: the same command with `--resume` starts at the next episode
/// and runs the session to its budget, keeping the episodes before the kill.
#[cfg(unix)]
fn killed_session_resumes_after_its_last_episode(config: &str, pre: &str, out: &str) {
    let command = || {
        let mut c = Command::new(env!("CARGO_BIN_EXE_farl"));
        c.args(["finetune", "--config", config, "--pretrained", pre])
            .args([
                "--episodes",
                "6",
                "--steps",
                "100000",
                "--eval-episodes",
                "0",
            ])
            .args(["--out", out]);
        c
    };
    let session = |extra: &[&str]| command().args(extra).output().unwrap();
    let mut run = common::KillOnDrop(
        command()
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let t0 = std::time::Instant::now();
    while saved_episodes(out).len() < 2 {
        assert!(t0.elapsed().as_secs() < 60, "no episode was saved");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    run.0.kill().unwrap(); // SIGKILL: no handler runs
    run.0.wait().unwrap();
    let before = saved_episodes(out);
    let k = before.len();
    assert!((2..6).contains(&k), "{k} episodes saved before the kill");
    // Without --resume the saved session is not overwritten.
    let refused = session(&[]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && err.contains("--resume"),
        "{err}"
    );
    let resumed = session(&["--resume"]);
    let err = String::from_utf8_lossy(&resumed.stderr);
    assert!(resumed.status.success(), "{err}");
    assert!(err.contains(&format!("after episode {k} ")), "{err}");
    let after = written_episodes(out);
    assert_eq!(after.len(), 6, "the session ran to its budget");
    // The counters go on from the save: env steps grow through the resume.
    let csv = std::fs::read_to_string(std::path::Path::new(out).join("episodes.csv")).unwrap();
    let steps: Vec<u64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "{steps:?}");
    for (i, (saved, written)) in before.iter().zip(&after).enumerate() {
        assert!(
            (saved.0 - written.0).abs() < 1e-3 && saved.1 == written.1,
            "episode {i}: saved {saved:?}, written {written:?}"
        );
    }
}

#[cfg(not(unix))]
fn killed_session_resumes_after_its_last_episode(_: &str, _: &str, _: &str) {}

/// Ctrl-C in a long session: the run so far is written, and the arm's motion ends at rest.
#[cfg(unix)]
fn interrupted_session_is_written_and_stops_the_arm(
    config: &str,
    pre: &str,
    out: &str,
    mock_lines: &std::sync::mpsc::Receiver<String>,
) {
    let mut run = common::KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_farl"))
            .args(["finetune", "--config", config, "--pretrained", pre])
            .args(["--steps", "100000", "--eval-episodes", "0", "--out", out])
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    // Some episodes in (the lockstep mock runs a 100-step episode in about a second).
    std::thread::sleep(std::time::Duration::from_secs(4));
    // SAFETY: sending a signal to our own child process.
    unsafe { libc::kill(run.0.id() as libc::pid_t, libc::SIGINT) };
    let status = run.0.wait().unwrap();
    let mut err = String::new();
    std::io::Read::read_to_string(&mut run.0.stderr.take().unwrap(), &mut err).unwrap();
    assert!(
        !status.success() && err.contains("interrupted after"),
        "{err}"
    );
    let s: serde_json::Value = serde_json::from_slice(
        &std::fs::read(std::path::Path::new(out).join("summary.json")).unwrap(),
    )
    .unwrap();
    let steps = s["env_steps"].as_u64().unwrap();
    assert!(steps > 0 && steps < 100_000, "{s}");
    assert!(std::path::Path::new(out)
        .join("policy/task_actor.ckpt")
        .is_file());
    // The mock's last report (it reports every 20 ms): every motion finished, at rest.
    std::thread::sleep(std::time::Duration::from_millis(300));
    let last = mock_lines
        .try_iter()
        .last()
        .expect("the mock reported its motions");
    let (started, finished) = {
        let n: Vec<u64> = last
            .split(|c: char| !c.is_ascii_digit())
            .filter_map(|t| t.parse().ok())
            .collect();
        (n[0], n[1])
    };
    assert_eq!(started, finished, "{last}");
    assert!(last.ends_with("speed 0.0000 m/s"), "{last}");
    // The interrupted session resumes and runs to a budget past where it stopped.
    let saved = saved_episodes(out).len();
    let budget = (saved + 2).to_string();
    let resumed = Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(["finetune", "--config", config, "--pretrained", pre])
        .args(["--steps", "100000", "--eval-episodes", "0", "--out", out])
        .args(["--episodes", &budget, "--resume"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&resumed.stderr);
    assert!(resumed.status.success(), "{err}");
    assert_eq!(written_episodes(out).len(), saved + 2, "{err}");
}

#[cfg(not(unix))]
fn interrupted_session_is_written_and_stops_the_arm(
    _: &str,
    _: &str,
    _: &str,
    _: &std::sync::mpsc::Receiver<String>,
) {
}
