//! Recovery policies: the actions that replace risky task actions.

use std::path::Path;

use ndarray::{Array2, ArrayView2, ArrayViewMut2};

use crate::error::{Error, Result};
use crate::fit::{FitContext, Requirement};
use crate::metrics::Metrics;
use crate::policy::Policy;

/// Produces actions that lead away from failure. Learned (π_rec, behaviour-cloned on recovery
/// demos) or planned (MPPI in the world model). Frozen during online fine-tuning.
pub trait RecoveryPolicy: Send {
    /// Writes a recovery action per row of `obs`. `task_policy` is given for planners that sample
    /// around it.
    fn recover_batch(
        &mut self,
        obs: ArrayView2<'_, f32>,
        task_policy: &dyn Policy,
        act_out: ArrayViewMut2<'_, f32>,
    ) -> Result<()>;

    /// [`RecoveryPolicy::recover_batch`] inside a VecEnv loop: `obs` holds this step's rows
    /// `env_rows` of the caller's envs (none, some or all), and it is called once per vectorised
    /// step, so a planner can carry state per env from one step to the next (MPPI starts from
    /// its previous plan). Stateless policies keep this default.
    fn recover_env_rows(
        &mut self,
        obs: ArrayView2<'_, f32>,
        env_rows: &[usize],
        task_policy: &dyn Policy,
        act_out: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        if env_rows.is_empty() {
            return Ok(());
        }
        self.recover_batch(obs, task_policy, act_out)
    }

    /// The episodes of the envs with `ended[i]` are over: forget what was carried for them.
    fn end_env_episodes(&mut self, _ended: &[bool]) {}

    /// Single-observation convenience over [`RecoveryPolicy::recover_batch`].
    fn recover(
        &mut self,
        obs: &[f32],
        task_policy: &dyn Policy,
        act_out: &mut [f32],
    ) -> Result<()> {
        let o = Array2::from_shape_vec((1, obs.len()), obs.to_vec()).map_err(|_| {
            Error::DimMismatch {
                what: "single recovery observation".into(),
                expected: obs.len(),
                got: 0,
            }
        })?;
        let mut a = Array2::zeros((1, act_out.len()));
        self.recover_batch(o.view(), task_policy, a.view_mut())?;
        for (dst, src) in act_out.iter_mut().zip(a.iter()) {
            *dst = *src;
        }
        Ok(())
    }

    /// Other components this recovery needs trained first (MPPI: the `world-model` critic).
    fn requires(&self) -> Vec<Requirement> {
        Vec::new()
    }

    /// Trains offline (`ctx.data.recovery`: recovery demos). Planners that only use a model keep
    /// the default, which does nothing.
    fn fit(&mut self, _ctx: &mut FitContext<'_>) -> Result<Metrics> {
        Ok(Metrics::new())
    }

    /// Persists learned state into `dir` (see [`crate::SafetyCritic::save`]).
    fn save(&self, _dir: &Path) -> Result<()> {
        Ok(())
    }
}
