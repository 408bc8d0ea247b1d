//! Online learners: consume executed transitions, update a policy.

use std::path::Path;

use ndarray::{ArrayView2, ArrayViewMut2};
use rand::RngCore;

use crate::error::{Error, Result};
use crate::metrics::Metrics;
use crate::policy::{ActMode, Policy};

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

/// An online RL algorithm (PPO, PPO-Lagrangian, P3O, CPO...). Every vectorised step the runner
/// asks `act` for the proposals, passes the executed step to `observe`, and calls `update`
/// whenever `ready()`.
pub trait Learner: Send {
    /// The policy being trained.
    fn policy(&self) -> &dyn Policy;

    /// Samples this step's proposals for `obs` into `actions_out`, drawing the noise from `rng`
    /// as `policy().act_batch` with [`ActMode::Sample`] does, and keeps what `observe` needs of
    /// them (log-probabilities, values: CleanRL's `get_action_and_value`), so that `observe` does
    /// not evaluate the policy again for rows the shield let through. The default samples from
    /// `policy()` and keeps nothing.
    fn act(
        &mut self,
        obs: ArrayView2<'_, f32>,
        rng: &mut dyn RngCore,
        actions_out: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        self.policy()
            .act_batch(obs, ActMode::Sample, rng, actions_out)
    }

    /// Records one vectorised step (the one `act` was last called for, or any other).
    fn observe(&mut self, batch: &StepBatch<'_>) -> Result<()>;

    /// True when enough data has been observed for an update (e.g. a full PPO rollout).
    fn ready(&self) -> bool;

    /// Performs the update(s) and returns their losses and statistics.
    fn update(&mut self) -> Result<Metrics>;

    /// Persists the learner's networks into `dir`.
    fn save(&self, dir: &Path) -> Result<()>;

    /// Writes everything the learner needs to go on exactly where it stands into `dir`: its
    /// networks, optimiser moments, the rollout collected so far, its random stream and
    /// counters. A session saved this way after an episode resumes there
    /// ([`Learner::load_state`]). The default refuses, so a session with a learner that cannot
    /// be resumed stops before its first step rather than after a crash.
    fn save_state(&self, dir: &Path) -> Result<()> {
        let _ = dir;
        Err(Error::Unsupported {
            component: "this learner".into(),
            operation: "saving its training state for a resumable session".into(),
        })
    }

    /// Restores what [`Learner::save_state`] wrote into a learner built from the same config
    /// and pre-training; refuses a state of another learner or of other network shapes.
    fn load_state(&mut self, dir: &Path) -> Result<()> {
        let _ = dir;
        Err(Error::Unsupported {
            component: "this learner".into(),
            operation: "resuming a saved session".into(),
        })
    }
}
