//! What `farl pretrain` trains and with which budgets: [`PretrainConfig`], read from a TOML file.
//!
//! ```toml
//! eval_episodes = 100
//!
//! [task_policy]            # the offline learner of the task policy and its options
//! name = "uni-o4"
//! handover_eval_episodes = 30
//!
//! [[critics]]              # every critic a method may use, trained and calibrated
//! name = "world-model"
//! steps = 3000
//!
//! [[critics]]
//! name = "q-safe"
//!
//! [[recoveries]]
//! name = "learned"
//! ```

use farl_core::{Error, PluginRef, Result};
use serde::{Deserialize, Serialize};

use crate::task_policy::UNI_O4;

/// The most failure transitions a pre-training collects.
pub const MAX_TRANSITIONS: usize = 50_000_000;

/// Budgets and components of the offline phase.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainConfig {
    /// The task policy's offline learner (`uni-o4`) and its options.
    pub task_policy: PluginRef,
    /// Safety critics to train and calibrate (`world-model`, `q-safe`): one pre-training serves
    /// every method of a task. A component one of them requires is trained too.
    pub critics: Vec<PluginRef>,
    /// Recovery policies to train (`learned`, `mppi`).
    pub recoveries: Vec<PluginRef>,
    /// Failure transitions to collect with the pre-trained task policy when the data folder has
    /// no failure demos (100,000: ~110–125 failures).
    pub failure_transitions: usize,
    /// Action noise of that collection (0.5).
    pub failure_noise: f32,
    /// Failure transitions collected afresh (another seed, same policy and noise) only to judge
    /// the critics a second time (200,000; 0: off). It is extra interaction with failures in it:
    /// free in simulation; on a robot, set it to 0.
    pub critic_eval_transitions: usize,
    /// Fraction of failure episodes held out to calibrate and judge the critics (0.2).
    pub heldout_fraction: f32,
    /// A held-out step is labelled "precedes a failure" when one follows within this many steps,
    /// for critics without a horizon of their own (10).
    pub label_horizon: usize,
    /// ε_safe of each critic: the lowest threshold whose false-positive rate on held-out safe
    /// steps is at most this (0.05).
    pub max_fpr: f64,
    /// Evaluation episodes of the pre-trained task policy in the task env (100).
    pub eval_episodes: usize,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        Self {
            task_policy: PluginRef::named(UNI_O4),
            critics: vec![PluginRef::named("world-model"), PluginRef::named("q-safe")],
            recoveries: vec![PluginRef::named("learned"), PluginRef::named("mppi")],
            failure_transitions: 100_000,
            failure_noise: 0.5,
            critic_eval_transitions: 200_000,
            heldout_fraction: 0.2,
            label_horizon: 10,
            max_fpr: 0.05,
            eval_episodes: 100,
        }
    }
}

impl PretrainConfig {
    /// Reads a TOML file of `PretrainConfig` keys; `context` names it in errors.
    pub fn from_toml_str(text: &str, context: &str) -> Result<Self> {
        let cfg: Self = toml::from_str(text).map_err(|e| Error::Config {
            context: context.to_string(),
            message: e.to_string().trim().to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Refuses values that would run wrong, naming the key and the range.
    pub fn validate(&self) -> Result<()> {
        use farl_core::validate::{Checker, MAX_HORIZON};
        let c = Checker::new("pretrain config");
        c.in_half_open("heldout_fraction", self.heldout_fraction, 0.0, 0.5)?;
        if !(0.0..1.0).contains(&self.max_fpr) {
            return Err(c.error(
                "max_fpr",
                format_args!("must be in [0, 1), got {}", self.max_fpr),
            ));
        }
        c.non_negative("failure_noise", self.failure_noise)?;
        c.count("label_horizon", self.label_horizon, 1, MAX_HORIZON)?;
        c.count(
            "failure_transitions",
            self.failure_transitions,
            1,
            MAX_TRANSITIONS,
        )?;
        c.count(
            "critic_eval_transitions",
            self.critic_eval_transitions,
            0,
            MAX_TRANSITIONS,
        )?;
        c.count("eval_episodes", self.eval_episodes, 0, 100_000)?;
        for (kind, list) in [("critics", &self.critics), ("recoveries", &self.recoveries)] {
            for (i, p) in list.iter().enumerate() {
                if list[..i].iter().any(|q| q.name == p.name) {
                    return Err(c.error(kind, format_args!("lists `{}` twice", p.name)));
                }
            }
        }
        Ok(())
    }
}
