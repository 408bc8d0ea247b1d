//! The `scripted` device: FailureBench's scripted policies at the teleop interface, so the whole
//! recording path (device → recorder → env → dataset) runs without a person, in tests and dry
//! runs against `farl robot mock-franka`. What it "presses" per demo kind:
//!
//! - **task**: the task's scripted medium policy with the task demos' action noise
//!   ([`DemoConfig::for_task`]); the env ends the episode;
//! - **failure**: the task's near-failure explorer with the failure demos' noise (0.5); the env
//!   flags the failure (cost 1, terminal), or the episode runs to its time limit and is kept as
//!   a safe one, as simulated failure demos keep some;
//! - **recovery**: the explorer with noise for an approach of 20–50% of the episode (drawn per
//!   episode), then [`Mark::Record`], then the scripted recovery for the task's recovery
//!   horizon, then [`Mark::Success`]: the person's "drive near a failure, then show the way
//!   out".

use farl_core::rng::rng_from_seed;
use farl_core::{ActMode, DemoKind, Error, Policy, Result};
use farl_envs::demos::{self, DemoConfig};
use farl_envs::{scripted, Task};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{Mark, Teleop, TeleopInput, TELEOP_AXES};

/// A scripted policy as a teleop device (see the module docs).
pub struct ScriptedTeleop {
    kind: DemoKind,
    driver: Box<dyn Policy>,
    recovery: Box<dyn Policy>,
    noise: f32,
    recovery_steps: usize,
    max_steps: usize,
    rng: ChaCha8Rng,
    step: usize,
    approach: usize,
    action: Vec<f32>,
}

impl ScriptedTeleop {
    /// The device for `kind` demos of FailureBench task `task`.
    pub fn new(task: &str, kind: DemoKind) -> Result<Self> {
        let task = Task::from_name(task)?;
        let cfg = DemoConfig::for_task(task);
        let (driver, noise) = match kind {
            DemoKind::Task => (scripted::medium(task), cfg.task_noise),
            DemoKind::Recovery => (demos::near_failure_explorer(task), cfg.near_failure_noise),
            DemoKind::Failure => (demos::near_failure_explorer(task), cfg.failure_noise),
            DemoKind::Online => {
                return Err(Error::Config {
                    context: "teleop `scripted`".into(),
                    message: "`online` transitions come from fine-tuning, not from teleoperation"
                        .into(),
                })
            }
        };
        let act_dim = driver.act_dim();
        if act_dim > TELEOP_AXES {
            return Err(Error::Config {
                context: "teleop `scripted`".into(),
                message: format!(
                    "task `{}` has {act_dim} action dims, teleop drives {TELEOP_AXES}",
                    task.name()
                ),
            });
        }
        Ok(Self {
            kind,
            driver,
            recovery: scripted::recovery(task),
            noise,
            recovery_steps: demos::recovery_horizon(task),
            max_steps: task.control().max_episode_steps(),
            rng: rng_from_seed(0),
            step: 0,
            approach: 0,
            action: vec![0.0; act_dim],
        })
    }
}

impl Teleop for ScriptedTeleop {
    fn name(&self) -> &str {
        "scripted"
    }

    fn begin_episode(&mut self, _episode: usize, seed: u64) -> Result<()> {
        self.rng = rng_from_seed(seed);
        self.step = 0;
        self.approach = self
            .rng
            .gen_range(self.max_steps / 5..=(self.max_steps / 2).max(self.max_steps / 5));
        Ok(())
    }

    fn poll(&mut self, obs: &[f32], _now: f64) -> Result<TeleopInput> {
        let recovering = self.kind == DemoKind::Recovery && self.step >= self.approach;
        let mark = match self.kind {
            DemoKind::Recovery if self.step == self.approach => Some(Mark::Record),
            DemoKind::Recovery if self.step == self.approach + self.recovery_steps => {
                Some(Mark::Success)
            }
            _ => None,
        };
        let (policy, noise) = if recovering {
            (&self.recovery, 0.0)
        } else {
            (&self.driver, self.noise)
        };
        policy.act(obs, ActMode::Mean, &mut self.rng, &mut self.action)?;
        scripted::add_noise(&mut self.action, noise, &mut self.rng);
        let mut action = [0.0; TELEOP_AXES];
        for (out, &a) in action.iter_mut().zip(&self.action) {
            *out = a.clamp(-1.0, 1.0);
        }
        self.step += 1;
        Ok(TeleopInput {
            action,
            mark,
            stale: false,
        })
    }
}
