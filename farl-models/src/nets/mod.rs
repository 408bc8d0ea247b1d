//! Networks the algorithms use: the Gaussian task/recovery policy, value and Q networks (single,
//! twin, ensemble), Recovery RL's Q-safe net and the dynamics ensemble for Uni-O4's off-policy
//! evaluation. Each owns its [`ParamStore`](crate::nn::ParamStore), a serde config (saved in
//! checkpoints) and an optional observation normaliser applied to raw observations.

mod dynamics;
mod policy;
mod value;

pub use dynamics::{DynamicsEnsemble, DynamicsEnsembleConfig};
pub use policy::{GaussianPolicy, GaussianPolicyConfig, StdMode};
pub use value::{QNet, QNetConfig, QSafeNet, ValueNet, ValueNetConfig};

use std::sync::Mutex;

use farl_core::ObsNormalizer;
use ndarray::ArrayView2;

use crate::error::{check_dim, check_finite, Result};

/// Copies `obs` (any layout) into a row-major buffer after checking width and finiteness, and
/// applies the normaliser.
pub(crate) fn prepare_obs(
    what: &str,
    obs: ArrayView2<'_, f32>,
    dim: usize,
    norm: Option<&ObsNormalizer>,
    out: &mut Vec<f32>,
) -> Result<()> {
    check_dim(&format!("{what} observation width"), dim, obs.ncols())?;
    out.clear();
    match obs.as_slice() {
        Some(s) => out.extend_from_slice(s),
        None => out.extend(obs.iter().copied()),
    }
    check_finite(&format!("{what} observations"), out)?;
    if let Some(n) = norm {
        for row in out.chunks_exact_mut(dim) {
            n.apply(row);
        }
    }
    Ok(())
}

/// Copies a `(rows, cols)` view into a row-major buffer after checking width and finiteness.
pub(crate) fn prepare_plain(
    what: &str,
    v: ArrayView2<'_, f32>,
    dim: usize,
    out: &mut Vec<f32>,
) -> Result<()> {
    prepare_obs(what, v, dim, None, out)
}

/// `[a | b]` row by row.
pub(crate) fn concat_rows(a: &[f32], ca: usize, b: &[f32], cb: usize, out: &mut Vec<f32>) {
    let rows = a.len() / ca.max(1);
    out.clear();
    for r in 0..rows {
        out.extend_from_slice(&a[r * ca..(r + 1) * ca]);
        out.extend_from_slice(&b[r * cb..(r + 1) * cb]);
    }
}

/// An inference copy rebuilt whenever the source store's version changes, kept behind a
/// `Mutex` so `&self` methods (the `Policy` trait) can use it and the network can be shared
/// between threads (which then take turns on the copy).
#[derive(Debug, Default)]
pub(crate) struct FastCache<F> {
    cell: Mutex<Option<(u64, F)>>,
}

impl<F> FastCache<F> {
    pub(crate) fn new() -> Self {
        Self {
            cell: Mutex::new(None),
        }
    }

    /// Runs `f` on an up-to-date copy, rebuilding it with `build` if `version` moved.
    pub(crate) fn with<R>(
        &self,
        version: u64,
        build: impl FnOnce() -> F,
        f: impl FnOnce(&mut F) -> R,
    ) -> R {
        // A panic inside `f` leaves at worst a stale copy, which the version check replaces.
        let mut slot = self.cell.lock().unwrap_or_else(|e| e.into_inner());
        if slot.as_ref().map(|(v, _)| *v) != Some(version) {
            *slot = Some((version, build()));
        }
        f(&mut slot.as_mut().expect("just built").1)
    }
}

impl<F> Clone for FastCache<F> {
    fn clone(&self) -> Self {
        Self::new()
    }
}
