//! Safety critics: estimate the near-future constraint-violation risk C_H of taking an action.

use std::path::Path;

use ndarray::{Array2, ArrayView2};

use crate::dataset::Dataset;
use crate::error::Result;
use crate::metrics::Metrics;
use crate::policy::Policy;

/// Budget and seed for offline training entry points.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FitOptions {
    /// Gradient steps (or iterations) to run.
    pub steps: usize,
    /// Minibatch size.
    pub batch_size: usize,
    /// Seed for sampling and initialisation.
    pub seed: u64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            steps: 10_000,
            batch_size: 256,
            seed: 0,
        }
    }
}

/// Rates (observation, proposed action) pairs by predicted constraint risk, an estimate of
/// C_H = Σ γ_risk^i · P(C(s_i, a_i) = 1), in [0, 1+]. The shield swaps an action for a recovery
/// action when `risk > threshold()` (ε_safe).
///
/// `risk_batch` takes the current task policy because model-based critics roll it forward
/// (a_i = π_task(decode(z_i))), and the task policy changes during fine-tuning.
pub trait SafetyCritic: Send {
    /// ε_safe: actions rated above it are unsafe.
    fn threshold(&self) -> f32;

    /// Changes ε_safe (for sweeps and per-task tuning).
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
        let o = Array2::from_shape_vec((1, obs.len()), obs.to_vec()).expect("1 x n");
        let a = Array2::from_shape_vec((1, action.len()), action.to_vec()).expect("1 x m");
        let mut out = [0.0f32];
        self.risk_batch(o.view(), a.view(), task_policy, &mut out)?;
        Ok(out[0])
    }

    /// Trains the critic offline on labelled transitions (task + failure demos).
    fn fit(
        &mut self,
        data: &Dataset,
        task_policy: &dyn Policy,
        options: &FitOptions,
    ) -> Result<Metrics>;

    /// Writes the critic's learned state into `dir` so that building it with
    /// `BuildContext::artifacts = dir` restores it. Stateless critics keep the default.
    fn save(&self, _dir: &Path) -> Result<()> {
        Ok(())
    }
}
