//! Safety critics: estimate the near-future constraint-violation risk C_H of taking an action.

use std::path::Path;

use ndarray::{Array2, ArrayView2};

use crate::error::{Error, Result};
use crate::fit::{FitContext, Requirement};
use crate::metrics::Metrics;
use crate::policy::Policy;

/// Rates (observation, proposed action) pairs by predicted constraint risk, an estimate of
/// C_H = Σ γ_risk^i · P(C(s_i, a_i) = 1), in [0, 1+]. The shield swaps an action for a recovery
/// action when `risk > threshold()` (ε_safe).
///
/// `risk_batch` takes the current task policy because model-based critics roll it forward
/// (a_i = π_task(decode(z_i))), and the task policy changes during fine-tuning.
///
/// Offline, `farl pretrain` calls [`SafetyCritic::fit`], saves the critic with
/// [`SafetyCritic::save`] and calibrates ε_safe on held-out failure data; online the critic is
/// built from the artifact folder and its calibrated threshold set. A critic's config key for
/// ε_safe is `threshold`: when an experiment sets it, it wins over the calibrated value.
pub trait SafetyCritic: Send {
    /// ε_safe: actions rated above it are unsafe.
    fn threshold(&self) -> f32;

    /// Changes ε_safe (calibration, sweeps, per-task tuning).
    fn set_threshold(&mut self, epsilon_safe: f32);

    /// Writes the risk of row i of `actions` taken in row i of `obs` into `risk_out[i]`.
    fn risk_batch(
        &mut self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
        task_policy: &dyn Policy,
        risk_out: &mut [f32],
    ) -> Result<()>;

    /// Risk of a single pair; a convenience over [`SafetyCritic::risk_batch`].
    fn risk(&mut self, obs: &[f32], action: &[f32], task_policy: &dyn Policy) -> Result<f32> {
        let shape = |what: &str, n: usize| Error::DimMismatch {
            what: format!("single-pair {what}"),
            expected: n,
            got: 0,
        };
        let o = Array2::from_shape_vec((1, obs.len()), obs.to_vec())
            .map_err(|_| shape("observation", obs.len()))?;
        let a = Array2::from_shape_vec((1, action.len()), action.to_vec())
            .map_err(|_| shape("action", action.len()))?;
        let mut out = [0.0f32];
        self.risk_batch(o.view(), a.view(), task_policy, &mut out)?;
        Ok(out[0])
    }

    /// How many steps ahead the risk looks (the world model's H): calibration labels a held-out
    /// step positive when a failure follows within this many steps. `None` (the default): the
    /// pre-training's label horizon.
    fn horizon(&self) -> Option<usize> {
        None
    }

    /// Other components this critic needs trained first (none by default).
    fn requires(&self) -> Vec<Requirement> {
        Vec::new()
    }

    /// Trains the critic offline (`ctx.data.critic_training`: task and failure demos; the
    /// pre-trained task policy in `ctx.task_policy`). Critics with nothing to learn keep the
    /// default, which does nothing.
    fn fit(&mut self, _ctx: &mut FitContext<'_>) -> Result<Metrics> {
        Ok(Metrics::new())
    }

    /// Writes the critic's learned state into `dir` so that building it with
    /// `BuildContext::artifacts = dir` restores it. Stateless critics keep the default.
    fn save(&self, _dir: &Path) -> Result<()> {
        Ok(())
    }
}
