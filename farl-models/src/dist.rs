//! Action distributions: the diagonal Gaussian (Uni-O4/PPO policies, actions = Gaussian samples)
//! and the tanh-squashed Gaussian (TD-MPC2's policy prior, actions in (−1, 1)).
//!
//! Each has a differentiable form over [`Mat`]s (for losses; `mean` and `log_std` carry tapes) and
//! plain `f32` functions for inference and tests. log-probabilities are summed over action
//! dimensions, so a batch gives a `(rows, 1)` column.

use dfdx::prelude::*;
use rand::Rng;
use rand_distr::StandardNormal;

use crate::nn::ops::sum_cols;
use crate::nn::{Dev, Mat};

/// ½·ln(2π).
pub const HALF_LN_2PI: f32 = 0.918_938_5;

/// log N(a; mean, exp(log_std)) summed over dimensions.
pub fn gaussian_log_prob(mean: &[f32], log_std: &[f32], a: &[f32]) -> f32 {
    mean.iter()
        .zip(log_std)
        .zip(a)
        .map(|((m, ls), x)| {
            let z = (x - m) * (-ls).exp();
            -0.5 * z * z - ls - HALF_LN_2PI
        })
        .sum()
}

/// Entropy of a diagonal Gaussian: Σ (log σ + ½ ln(2πe)).
pub fn gaussian_entropy(log_std: &[f32]) -> f32 {
    log_std.iter().map(|ls| ls + HALF_LN_2PI + 0.5).sum()
}

/// ln(1 − tanh(u)²) computed stably as 2·(ln 2 − u − softplus(−2u)).
pub fn log_one_minus_tanh_sq(u: f32) -> f32 {
    let x = -2.0 * u;
    let softplus = x.max(0.0) + (-x.abs()).exp().ln_1p();
    2.0 * (std::f32::consts::LN_2 - u - softplus)
}

/// log-density of `a = tanh(u)`, u ~ N(mean, σ): the Gaussian log-prob of u minus the tanh
/// Jacobian Σ ln(1 − tanh(u)²). `a` is clamped to ±(1 − 1e-6) before atanh.
pub fn tanh_gaussian_log_prob(mean: &[f32], log_std: &[f32], a: &[f32]) -> f32 {
    let u: Vec<f32> = a
        .iter()
        .map(|x| x.clamp(-1.0 + 1e-6, 1.0 - 1e-6).atanh())
        .collect();
    gaussian_log_prob(mean, log_std, &u) - u.iter().map(|&v| log_one_minus_tanh_sq(v)).sum::<f32>()
}

/// Draws `mean + σ·ε` into `out` from an explicit RNG.
pub fn gaussian_sample(
    mean: &[f32],
    log_std: &[f32],
    rng: &mut (impl Rng + ?Sized),
    out: &mut [f32],
) {
    for ((o, m), ls) in out.iter_mut().zip(mean).zip(log_std) {
        let e: f32 = rng.sample(StandardNormal);
        *o = m + ls.exp() * e;
    }
}

/// A batch of diagonal Gaussians with differentiable parameters (`(rows, act_dim)` each).
pub struct DiagGaussian<T> {
    /// Means.
    pub mean: Mat<T>,
    /// log standard deviations.
    pub log_std: Mat<T>,
}

impl<T: Tape<f32, Dev> + Merge<T>> DiagGaussian<T> {
    /// log π(a) per row, `(rows, 1)`, differentiable in mean and log-std.
    pub fn log_prob(self, actions: &Mat) -> Mat<T> {
        assert_eq!(self.mean.shape(), actions.shape(), "actions shape");
        let inv_std = self.log_std.with_empty_tape().negate().exp();
        let z = (self.mean - actions.clone()) * inv_std;
        let per_dim = z.square() * -0.5 - self.log_std - HALF_LN_2PI;
        sum_cols(per_dim)
    }

    /// log π(a) and the entropy per row (both `(rows, 1)`), sharing one pass over the parameters.
    pub fn log_prob_and_entropy(self, actions: &Mat) -> (Mat<T>, Mat<T>) {
        let ent = sum_cols(self.log_std.with_empty_tape() + (HALF_LN_2PI + 0.5));
        (self.log_prob(actions), ent)
    }

    /// Entropy per row, `(rows, 1)`.
    pub fn entropy(self) -> Mat<T> {
        sum_cols(self.log_std + (HALF_LN_2PI + 0.5))
    }
}

/// A batch of tanh-squashed Gaussians with differentiable pre-squash parameters.
pub struct TanhGaussian<T> {
    /// Means of the pre-squash Gaussian.
    pub mean: Mat<T>,
    /// Its log standard deviations.
    pub log_std: Mat<T>,
}

/// Σ over columns of ln(1 − tanh(u)²) = 2·(ln 2 − u − softplus(−2u)), differentiable.
fn log_jacobian<T: Tape<f32, Dev> + Merge<T>>(u: Mat<T>) -> Mat<T> {
    let x = u.with_empty_tape() * -2.0;
    let softplus = x.with_empty_tape().relu() + (x.abs().negate().exp() + 1.0).ln();
    sum_cols((u.negate() - softplus + std::f32::consts::LN_2) * 2.0)
}

impl<T: Tape<f32, Dev> + Merge<T>> TanhGaussian<T> {
    /// Reparameterised sample `a = tanh(mean + σ·ε)` for given standard-normal noise `eps`, with
    /// its log-density `(rows, 1)`; both differentiable (SAC/TD-MPC2-style policy losses). The
    /// mean's tape travels with the action and the log-std's with the log-density, so a loss must
    /// use both (as every entropy-regularised actor loss does) for all gradients to arrive.
    pub fn rsample(self, eps: &Mat) -> (Mat<T>, Mat<T>) {
        assert_eq!(self.mean.shape(), eps.shape(), "noise shape");
        let std = self.log_std.with_empty_tape().exp();
        let u = self.mean + std * eps.clone();
        let gauss = sum_cols(self.log_std.negate() - HALF_LN_2PI + eps.clone().square() * -0.5);
        let logp = gauss - log_jacobian(u.with_empty_tape());
        (u.tanh(), logp)
    }

    /// log π(a) per row for actions in (−1, 1) (clamped to ±(1 − 1e-6)), differentiable.
    pub fn log_prob(self, actions: &Mat) -> Mat<T> {
        let u_vals: Vec<f32> = actions
            .as_vec()
            .iter()
            .map(|x| x.clamp(-1.0 + 1e-6, 1.0 - 1e-6).atanh())
            .collect();
        let u = actions.device().tensor_from_vec(u_vals, *actions.shape());
        let jac: Vec<f32> = u
            .as_vec()
            .iter()
            .map(|&v| log_one_minus_tanh_sq(v))
            .collect();
        let jac_sum: Vec<f32> = jac
            .chunks_exact(actions.shape().1)
            .map(|r| r.iter().sum())
            .collect();
        let jac_t = actions
            .device()
            .tensor_from_vec(jac_sum, (actions.shape().0, 1));
        DiagGaussian {
            mean: self.mean,
            log_std: self.log_std,
        }
        .log_prob(&u)
            - jac_t
    }
}
