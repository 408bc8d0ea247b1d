//! Policies: anything that maps observations to actions (scripted experts, networks, recoveries).

use ndarray::{ArrayView2, ArrayViewMut2};
use rand::RngCore;

use crate::error::{Error, Result};

/// How a stochastic policy picks its action.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActMode {
    /// Draw from the action distribution (exploration, data collection).
    Sample,
    /// Take the distribution's mode/mean (evaluation, world-model rollouts).
    Mean,
}

/// A map from observations to actions. `&self` so that a critic can roll a policy forward while a
/// learner owns it; implementations that need scratch space keep it behind interior mutability.
pub trait Policy: Send {
    /// Observation length this policy expects.
    fn obs_dim(&self) -> usize;
    /// Action length it writes.
    fn act_dim(&self) -> usize;

    /// Writes one action for one observation.
    fn act(
        &self,
        obs: &[f32],
        mode: ActMode,
        rng: &mut dyn RngCore,
        act_out: &mut [f32],
    ) -> Result<()>;

    /// Batched form: row i of `act_out` for row i of `obs`. Network policies override this with a
    /// single batched forward pass.
    fn act_batch(
        &self,
        obs: ArrayView2<'_, f32>,
        mode: ActMode,
        rng: &mut dyn RngCore,
        mut act_out: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        check_batch(obs.nrows(), act_out.nrows(), "policy act_batch rows")?;
        for (o, mut a) in obs.rows().into_iter().zip(act_out.rows_mut()) {
            let o = o.as_slice().ok_or_else(|| layout_error("observations"))?;
            let a = a.as_slice_mut().ok_or_else(|| layout_error("actions"))?;
            self.act(o, mode, rng, a)?;
        }
        Ok(())
    }

    /// log π(a|s) where the policy has a density (None for deterministic scripted policies).
    fn log_prob(&self, _obs: &[f32], _action: &[f32]) -> Option<f32> {
        None
    }

    /// A stamp of the current parameters: equal stamps mean the same actions, a changed policy
    /// gets a new one (network policies: their parameter store's version). `None`: not tracked.
    /// With [`Policy::boxed_clone`] it lets a component keep a copy for another thread and
    /// refresh it only when the policy changes (the world-model critic's ensemble does).
    fn stamp(&self) -> Option<u64> {
        None
    }

    /// An independent copy that acts the same (`Policy` is `Send` but not `Sync`, so another
    /// thread needs its own). `None`: the policy cannot be copied.
    fn boxed_clone(&self) -> Option<Box<dyn Policy>> {
        None
    }
}

pub(crate) fn check_batch(expected: usize, got: usize, what: &str) -> Result<()> {
    if expected != got {
        return Err(Error::DimMismatch {
            what: what.to_string(),
            expected,
            got,
        });
    }
    Ok(())
}

pub(crate) fn layout_error(what: &str) -> Error {
    Error::DimMismatch {
        what: format!("{what} batch must be in standard (row-major) layout"),
        expected: 0,
        got: 0,
    }
}
