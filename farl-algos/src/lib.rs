//! farl-algos: the FARL method and its baselines.
//!
//! Shared machinery, one concept per module: [`rollout`] (the on-policy buffer),
//! [`gae`], [`clip`] (PPO-clip's actor step), [`epochs`] (the minibatch loop of PPO-style
//! updates), [`normalize`] (offline observation statistics, reward scale), [`shield`] (proposed
//! action → C_H → executed action), [`methods`] (a method = a composition of registry names) and
//! [`runner`] (the online fine-tuning loop and its per-episode metrics).

#![warn(missing_docs)]

pub mod artifacts;
pub mod clip;
pub mod critic_eval;
pub mod epochs;
pub mod finetune;
pub mod gae;
pub mod learned_recovery;
pub mod methods;
pub mod mppi;
pub mod normalize;
pub mod ppo;
pub mod pretrain;
pub mod q_safe;
pub mod rollout;
pub mod runner;
pub mod safe_rl;
pub mod session;
pub mod shield;
pub mod task_policy;
#[cfg(test)]
mod toy;
pub mod uni_o4;
pub mod world_model_critic;

/// Referenced by the facade so the linker keeps this crate's `inventory` plugin registrations.
pub fn link() {}
