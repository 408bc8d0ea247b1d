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

/// Inference copies of a network, rebuilt whenever the source store's version changes, kept
/// behind a `Mutex` so `&self` methods (the `Policy` trait) can use them and the network can be
/// shared between threads. Each user takes a copy out for the length of its work and puts it
/// back, so threads working at once each get their own (built the first time two overlap) instead
/// of queueing for one.
#[derive(Debug, Default)]
pub(crate) struct FastCache<F> {
    pool: Mutex<Vec<(u64, F)>>,
}

impl<F> FastCache<F> {
    pub(crate) fn new() -> Self {
        Self {
            pool: Mutex::new(Vec::new()),
        }
    }

    /// Runs `f` on an up-to-date copy, rebuilding it with `build` if `version` moved.
    pub(crate) fn with<R>(
        &self,
        version: u64,
        build: impl FnOnce() -> F,
        f: impl FnOnce(&mut F) -> R,
    ) -> R {
        let mut copy = self.take(version, build);
        let out = f(&mut copy);
        self.put_back(version, copy);
        out
    }

    /// Takes a copy at `version` out of the pool (building one if none is free), for work that
    /// keeps state in it across several calls; hand it back with [`FastCache::put_back`].
    pub(crate) fn take(&self, version: u64, build: impl FnOnce() -> F) -> F {
        // A panic while a copy is out loses only that copy.
        let mut pool = self.pool.lock().unwrap_or_else(|e| e.into_inner());
        pool.retain(|(v, _)| *v == version);
        let free = pool.pop();
        drop(pool);
        free.map_or_else(build, |(_, copy)| copy)
    }

    /// Returns a copy taken at `version` to the pool.
    pub(crate) fn put_back(&self, version: u64, copy: F) {
        let mut pool = self.pool.lock().unwrap_or_else(|e| e.into_inner());
        pool.push((version, copy));
    }
}

impl<F> Clone for FastCache<F> {
    fn clone(&self) -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::FastCache;
    use std::cell::Cell;

    #[test]
    fn overlapping_users_get_a_copy_each_and_a_new_version_rebuilds() {
        let cache = FastCache::<u32>::new();
        let builds = Cell::new(0u32);
        let build = || {
            builds.set(builds.get() + 1);
            builds.get()
        };
        // Two users at once (two threads): the second cannot have the first one's copy.
        let first = cache.take(1, build);
        let second = cache.take(1, build);
        assert_ne!(first, second);
        cache.put_back(1, first);
        cache.put_back(1, second);
        // Both copies are reused while the version holds.
        assert_eq!(cache.with(1, build, |c| *c), second);
        let (a, b) = (cache.take(1, build), cache.take(1, build));
        assert_eq!(builds.get(), 2);
        cache.put_back(1, a);
        cache.put_back(1, b);
        // A new version drops both stale copies and builds one.
        assert_eq!(cache.with(2, build, |c| *c), 3);
        assert_eq!(cache.pool.lock().unwrap().len(), 1);
    }
}
