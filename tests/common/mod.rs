//! What several integration tests share: a `farl robot mock-franka` process on loopback, a
//! pre-training config at tiny budgets and a pre-training folder of untrained networks. (Each test crate uses some of it.)
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

use farl::algos::artifacts::{ComponentRecord, Manifest, TASK_ACTOR, TASK_VALUE};
use farl::core::registry::PluginKind;
use farl::core::Env;
use farl::models::checkpoint::Checkpoint;

/// Runs the `farl` binary with `args`, asserting it succeeds (its output in the message if not).
pub fn farl(args: &[&str]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "farl {args:?}\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The `[env]` section of an experiment run on the Franka at `addr` (the mock), scoring the
/// Franka twin `task`.
pub fn robot_env_section(task: &str, addr: &str) -> String {
    format!(
        r#"[env]
name = "robot"
task = "{task}"
robot = {{ name = "franka", addr = "{addr}" }}
"#
    )
}

/// A child process killed when the test ends, pass or fail.
pub struct KillOnDrop(pub std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `farl robot mock-franka --lockstep` on a free loopback port; returns the process and
/// the address it listens on.
pub fn mock_franka() -> (KillOnDrop, String) {
    mock_franka_with(&[])
}

/// [`mock_franka`] with more of its flags (fault knobs).
pub fn mock_franka_with(faults: &[&str]) -> (KillOnDrop, String) {
    let (mock, addr, _lines) = mock_franka_watched(faults);
    (mock, addr)
}

/// [`mock_franka_with`], and the mock's later stdout lines (its `mock: motions started …`
/// reports) as they come.
pub fn mock_franka_watched(
    faults: &[&str],
) -> (KillOnDrop, String, std::sync::mpsc::Receiver<String>) {
    let mut mock = KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_farl"))
            .args([
                "robot",
                "mock-franka",
                "--listen",
                "127.0.0.1:0",
                "--lockstep",
            ])
            .args(faults)
            .stdout(Stdio::piped())
            .spawn()
            .expect("mock starts"),
    );
    let mut line = String::new();
    let mut out = BufReader::new(mock.0.stdout.take().expect("piped stdout"));
    out.read_line(&mut line)
        .expect("the mock prints its address");
    let addr = line
        .split_whitespace()
        .find(|w| w.starts_with("127.0.0.1:"))
        .unwrap_or_else(|| panic!("no address in `{line}`"))
        .to_string();
    // Keep reading, so the mock never blocks on a full pipe.
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in out.lines().map_while(|l| l.ok()) {
            let _ = tx.send(line);
        }
    });
    (mock, addr, rx)
}

/// A `farl pretrain` config at tiny budgets: the Uni-O4 task policy and learned recovery, the
/// critics of `critics` (TOML `[[critics]]` sections), `failure_transitions` of failure data.
pub fn tiny_pretrain(failure_transitions: usize, critics: &str) -> String {
    format!(
        r#"
failure_transitions = {failure_transitions}
critic_eval_transitions = 0
eval_episodes = 2

[task_policy]
name = "uni-o4"
handover_eval_episodes = 0
[task_policy.recipe]
members = 2
value_steps = 50
q_steps = 50
bc_steps = 100
dyn_steps = 10
improve_steps = 0

{critics}

[[recoveries]]
name = "learned"
[recoveries.uni_o4]
members = 1
value_steps = 20
q_steps = 20
bc_steps = 100
improve_steps = 0
"#
    )
}

/// A finished pre-training folder for `task` with untrained networks (no real training needed
/// to be refused): a task policy and V, and a world-model critic record calibrated at 0.1.
pub fn untrained_pretraining(dir: &Path, task: &str) {
    let spec = farl::envs::FailureBench::by_name(task)
        .unwrap()
        .spec()
        .clone();
    let norm = farl::core::ObsNormalizer::identity(spec.obs_dim);
    let mut m = Manifest::new(task, spec.obs_dim, spec.act_dim, norm.clone(), Some(1.0));
    m.set_record(
        PluginKind::Critic,
        ComponentRecord {
            name: "world-model".into(),
            config: toml::Table::new(),
            threshold: Some(0.1),
            metrics: Default::default(),
        },
    );
    m.set_record(
        PluginKind::Recovery,
        ComponentRecord {
            name: "learned".into(),
            config: toml::Table::new(),
            threshold: None,
            metrics: Default::default(),
        },
    );
    m.complete = true;
    std::fs::create_dir_all(dir).unwrap();
    m.save(dir).unwrap();
    let pcfg = farl::models::GaussianPolicyConfig::new(spec.obs_dim, spec.act_dim)
        .hidden(&[8])
        .normalizer(norm.clone());
    farl::models::GaussianPolicy::new(pcfg, 1)
        .save(dir.join(TASK_ACTOR))
        .unwrap();
    let vcfg = farl::models::ValueNetConfig::new(spec.obs_dim)
        .hidden(&[8])
        .normalizer(norm);
    farl::models::ValueNet::new(vcfg, 2)
        .unwrap()
        .save(dir.join(TASK_VALUE))
        .unwrap();
}
