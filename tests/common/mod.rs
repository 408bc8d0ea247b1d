//! What several integration tests share: a `farl robot mock-franka` process on loopback and a
//! pre-training config at tiny budgets. (Each test crate uses some of it.)
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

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
    BufReader::new(mock.0.stdout.take().expect("piped stdout"))
        .read_line(&mut line)
        .expect("the mock prints its address");
    let addr = line
        .split_whitespace()
        .find(|w| w.starts_with("127.0.0.1:"))
        .unwrap_or_else(|| panic!("no address in `{line}`"))
        .to_string();
    (mock, addr)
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
