//! Online learners: consume executed transitions, update a policy.

use std::path::Path;

use ndarray::ArrayView2;

use crate::error::Result;
use crate::metrics::Metrics;
use crate::policy::Policy;

/// One vectorised env step as the learner sees it: what was observed, what was *executed* (after
/// the shield), and what came of it. Rows are envs.
#[derive(Clone, Copy, Debug)]
pub struct StepBatch<'a> {
    /// Observations the actions were chosen in.
    pub obs: ArrayView2<'a, f32>,
    /// Executed actions (the recovery action where the shield intervened).
    pub actions: ArrayView2<'a, f32>,
    /// The learner's own proposals, sampled from its policy: equal to `actions` where the shield
    /// did not intervene. A learner may train on them instead, treating the shield as part of
    /// the environment (Recovery RL's task-policy transitions).
    pub proposed: ArrayView2<'a, f32>,
    /// Rewards.
    pub rewards: &'a [f32],
    /// Constraint costs.
    pub costs: &'a [f32],
    /// Episode ended by the task or a failure.
    pub terminated: &'a [bool],
    /// Episode cut by the time limit.
    pub truncated: &'a [bool],
    /// Observation reached, before any auto-reset (for value bootstrapping).
    pub next_obs: ArrayView2<'a, f32>,
    /// Where the shield replaced the task action.
    pub shielded: &'a [bool],
}

/// An online RL algorithm (PPO, PPO-Lagrangian, P3O, CPO...). The runner asks `policy()` for
/// actions, passes each executed step to `observe`, and calls `update` whenever `ready()`.
pub trait Learner: Send {
    /// The policy being trained.
    fn policy(&self) -> &dyn Policy;

    /// Records one vectorised step.
    fn observe(&mut self, batch: &StepBatch<'_>) -> Result<()>;

    /// True when enough data has been observed for an update (e.g. a full PPO rollout).
    fn ready(&self) -> bool;

    /// Performs the update(s) and returns their losses and statistics.
    fn update(&mut self) -> Result<Metrics>;

    /// Persists the learner's networks into `dir`.
    fn save(&self, dir: &Path) -> Result<()>;
}
