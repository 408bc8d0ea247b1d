//! PPO-clip's actor step (Schulman et al. 2017), the one online PPO, PPO-Lagrangian, P3O and
//! Uni-O4's offline improvement all take. On a minibatch of states s, actions a, behaviour
//! log-probabilities log π_old(a|s), advantages A and row weights w ∈ {0, 1} (0: the actor leaves
//! the row out, see [`crate::rollout::ShieldedSteps`]):
//!
//!   r = exp(clamp(log π(a|s) − log π_old(a|s), ±[`MAX_LOG_RATIO`]))
//!   L = −Σ w·min(r·A, clip(r, 1 ± ε)·A) / Σ w − c_ent·E[H(π(·|s))] + penalty(r)
//!
//! then one Adam step on L. Every step reports the same statistics ([`PolicyStats`]): the
//! approximate KL(π_old ‖ π) ≈ E_w[(r − 1) − log r], the fraction of rows with |r − 1| > ε (both
//! over the rows the actor learns from) and the mean entropy.

use dfdx::prelude::*;
use farl_core::{Metrics, Policy, Result};
use farl_models::nets::GaussianPolicy;
use farl_models::nn::{trace, Adam, Dev, Mat, Tp};
use ndarray::ArrayView2;

/// Bound on |log π/π_old| before exponentiation: a recovery action can sit far in the task
/// policy's tail, where a small change of σ moves log π by thousands; clamping keeps exp finite
/// (outside the clip range the surrogate has no gradient anyway).
pub const MAX_LOG_RATIO: f32 = 20.0;

/// A scalar loss on the tape.
pub type Loss = Tensor<(), f32, Cpu, Tp>;

/// One minibatch of the actor's surrogate, row-major.
#[derive(Clone, Copy, Debug)]
pub struct ActorBatch<'a> {
    /// Which rows of the source (rollout or dataset) the minibatch holds.
    pub rows: &'a [usize],
    /// Raw observations, `(rows, obs_dim)`.
    pub obs: ArrayView2<'a, f32>,
    /// Actions, `rows × act_dim` values.
    pub actions: &'a [f32],
    /// log π_old(a|s) per row.
    pub old_log_probs: &'a [f32],
    /// Advantage per row.
    pub advantages: &'a [f32],
    /// 1 for the rows the surrogate learns from, 0 for the rows it leaves out.
    pub weights: &'a [f32],
}

/// The row weights of a loss as a `(rows, 1)` column, and the mean they define.
pub struct RowWeights {
    col: Mat,
    rows: usize,
    count: f32,
}

impl RowWeights {
    /// Weights `w` (1 or 0 per row).
    pub fn new(dev: &Dev, w: &[f32]) -> Self {
        Self {
            col: dev.tensor_from_vec(w.to_vec(), (w.len(), 1)),
            rows: w.len(),
            count: w.iter().sum(),
        }
    }

    /// Every one of `rows` rows counts.
    pub fn all(dev: &Dev, rows: usize) -> Self {
        Self::new(dev, &vec![1.0; rows])
    }

    /// Σ w·x / Σ w of a `(rows, 1)` column (0 where no row counts). Written as
    /// mean(w·x)·rows/Σw, so with every row counting it is the plain mean, bit for bit.
    pub fn mean(&self, x: Mat<Tp>) -> Loss {
        (x * self.col.clone()).mean() * (self.rows as f32 / self.count.max(1.0))
    }
}

/// A differentiable term added to the actor's loss, a function of the minibatch's probability
/// ratios (P3O's cost penalty).
pub trait RatioPenalty {
    /// The term for `ratio`, the `(rows, 1)` ratios of `batch`; `weights` are its row weights.
    fn penalty(&mut self, ratio: Mat<Tp>, batch: &ActorBatch<'_>, weights: &RowWeights) -> Loss;
}

/// The clipped surrogate as a loss, −Σ w·min(r·A, clip(r, 1 ± ε)·A) / Σ w.
pub fn clip_loss(ratio: Mat<Tp>, adv: Mat, clip: f32, weights: &RowWeights) -> Loss {
    let surr1 = ratio.with_empty_tape() * adv.clone();
    let surr2 = ratio.clamp(1.0 - clip, 1.0 + clip) * adv;
    weights.mean(surr1.minimum(surr2)).negate()
}

/// The policy statistics every PPO-style update reports.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PolicyStats {
    /// E_w[(r − 1) − log r], Schulman's estimator of KL(π_old ‖ π).
    pub approx_kl: f32,
    /// E_w[|r − 1| > ε].
    pub clip_frac: f32,
    /// Mean entropy of π over the rows.
    pub entropy: f32,
}

impl PolicyStats {
    /// The statistics of per-row log-ratios log π − log π_old under row weights `weights`, clip
    /// range `clip`, and the mean entropy `entropy`.
    pub fn new(log_ratios: &[f32], weights: &[f32], clip: f32, entropy: f32) -> Self {
        let (mut kl, mut clipped, mut rows) = (0.0f32, 0usize, 0usize);
        for (&l, &w) in log_ratios.iter().zip(weights) {
            if w > 0.0 {
                kl += l.exp() - 1.0 - l;
                clipped += ((l.exp() - 1.0).abs() > clip) as usize;
                rows += 1;
            }
        }
        let rows = rows.max(1) as f32;
        Self {
            approx_kl: kl / rows,
            clip_frac: clipped as f32 / rows,
            entropy,
        }
    }

    /// Writes `policy/approx_kl`, `policy/clip_frac` and `policy/entropy`.
    pub fn write(&self, m: &mut Metrics) {
        m.insert("policy/approx_kl", self.approx_kl as f64);
        m.insert("policy/clip_frac", self.clip_frac as f64);
        m.insert("policy/entropy", self.entropy as f64);
    }
}

/// What one actor step reports.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepStats {
    /// The loss L, penalty included.
    pub loss: f32,
    /// Its policy statistics.
    pub policy: PolicyStats,
}

/// Means of [`StepStats`] over the steps of an update.
#[derive(Clone, Debug, Default)]
pub struct UpdateStats {
    sums: [f64; 4],
    steps: usize,
}

impl UpdateStats {
    /// Adds one step.
    pub fn add(&mut self, s: &StepStats) {
        let p = &s.policy;
        for (sum, v) in self
            .sums
            .iter_mut()
            .zip([s.loss, p.approx_kl, p.clip_frac, p.entropy])
        {
            *sum += v as f64;
        }
        self.steps += 1;
    }

    /// Steps added.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Writes the means as `loss/actor` and the [`PolicyStats`] keys.
    pub fn write(&self, m: &mut Metrics) {
        let mean = |k: usize| self.sums[k] / self.steps.max(1) as f64;
        m.insert("loss/actor", mean(0));
        m.insert("policy/approx_kl", mean(1));
        m.insert("policy/clip_frac", mean(2));
        m.insert("policy/entropy", mean(3));
    }
}

/// One PPO-clip step of `actor` on `batch` with clip range `clip`, entropy coefficient
/// `ent_coef` and an optional `penalty` term.
pub fn actor_step(
    actor: &mut GaussianPolicy,
    adam: &mut Adam,
    batch: &ActorBatch<'_>,
    clip: f32,
    ent_coef: f32,
    penalty: Option<&mut (dyn RatioPenalty + '_)>,
) -> Result<StepStats> {
    let rows = batch.rows.len();
    let dev = actor.dev().clone();
    let col = |v: &[f32]| dev.tensor_from_vec(v.to_vec(), (rows, 1));
    let x = actor.obs_tensor(batch.obs)?;
    let act = dev.tensor_from_vec(batch.actions.to_vec(), (rows, actor.act_dim()));
    let (new_lp, ent) = actor.dist(trace(x)).log_prob_and_entropy(&act);
    let log_ratio = (new_lp - col(batch.old_log_probs)).clamp(-MAX_LOG_RATIO, MAX_LOG_RATIO);
    let log_ratios = log_ratio.as_vec();
    let ratio = log_ratio.exp();
    // The penalty reads the ratios on a tape of its own, taken before the surrogate consumes them.
    let penalty_ratio = penalty.is_some().then(|| ratio.with_empty_tape());
    let weights = RowWeights::new(&dev, batch.weights);
    let surrogate = clip_loss(ratio, col(batch.advantages), clip, &weights);
    let ent_mean = ent.mean();
    let entropy = ent_mean.array();
    let mut loss = surrogate - ent_mean * ent_coef;
    if let (Some(p), Some(r)) = (penalty, penalty_ratio) {
        loss = loss + p.penalty(r, batch, &weights);
    }
    let value = loss.array();
    let mut grads = loss.backward();
    adam.step(actor.store_mut(), &mut grads);
    Ok(StepStats {
        loss: value,
        policy: PolicyStats::new(&log_ratios, batch.weights, clip, entropy),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use farl_models::nets::GaussianPolicyConfig;
    use farl_models::nn::{AdamConfig, ParamStore};

    #[test]
    fn weighted_mean_leaves_rows_out_and_equals_the_plain_mean_with_all_rows() {
        let mut store = ParamStore::new();
        let id = store.add("x", 4, 1, vec![1.0, 2.0, 3.0, 10.0]);
        let dev = store.dev().clone();
        let w = RowWeights::new(&dev, &[1.0, 1.0, 1.0, 0.0]);
        let m = w.mean(store.traced(id));
        assert_eq!(m.array(), 2.0);
        let mut g = m.backward();
        assert_eq!(
            store.grad(&mut g, id),
            &[1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0, 0.0]
        );
        let all = RowWeights::all(&dev, 4).mean(store.traced(id)).array();
        let plain: Tensor<(), f32, Cpu, _> = store.traced(id).mean();
        assert_eq!(all, plain.array());
        // No row counts: 0, not NaN.
        let none = RowWeights::new(&dev, &[0.0; 4])
            .mean(store.traced(id))
            .array();
        assert_eq!(none, 0.0);
    }

    #[test]
    fn statistics_count_only_learned_rows() {
        let l = [0.0f32, 0.5, -0.5, 3.0];
        let s = PolicyStats::new(&l, &[1.0, 1.0, 1.0, 0.0], 0.2, 1.5);
        let kl = ((0.5f32.exp() - 1.5) + ((-0.5f32).exp() - 0.5)) / 3.0;
        assert!((s.approx_kl - kl).abs() < 1e-6, "{}", s.approx_kl);
        // |e^0.5 − 1| and |e^−0.5 − 1| exceed 0.2; the excluded row does not count.
        assert!((s.clip_frac - 2.0 / 3.0).abs() < 1e-6);
        assert_eq!(s.entropy, 1.5);
        assert_eq!(PolicyStats::new(&l, &[0.0; 4], 0.2, 0.0).approx_kl, 0.0);
    }

    #[test]
    fn a_step_raises_the_probability_of_a_positive_advantage_action_and_skipped_rows_do_nothing() {
        let pi = || {
            GaussianPolicy::new(
                GaussianPolicyConfig::new(1, 1).hidden(&[8]),
                farl_core::rng::derive_seed(3, 1),
            )
        };
        let obs = ndarray::array![[0.3f32], [-0.4]];
        let actions = [0.8f32, -0.8];
        let step = |weights: [f32; 2]| {
            let mut actor = pi();
            let old = actor.log_probs(
                obs.view(),
                ndarray::ArrayView2::from_shape((2, 1), &actions).unwrap(),
            );
            let old = old.unwrap();
            let mut adam = Adam::new(AdamConfig::default().lr(1e-2));
            let batch = ActorBatch {
                rows: &[0, 1],
                obs: obs.view(),
                actions: &actions,
                old_log_probs: &old,
                advantages: &[1.0, 1.0],
                weights: &weights,
            };
            let s = actor_step(&mut actor, &mut adam, &batch, 0.2, 0.0, None).unwrap();
            let new = actor.log_probs(
                obs.view(),
                ndarray::ArrayView2::from_shape((2, 1), &actions).unwrap(),
            );
            (
                s,
                old,
                new.unwrap(),
                actor.store().flat() == pi().store().flat(),
            )
        };
        let (s, old, new, unmoved) = step([1.0, 1.0]);
        assert!(
            !unmoved && new[0] > old[0] && new[1] > old[1],
            "{old:?} → {new:?}"
        );
        // At π = π_old the surrogate is −E[A] and nothing is clipped yet.
        assert!(
            (s.loss + 1.0).abs() < 1e-6 && s.policy.clip_frac == 0.0,
            "{s:?}"
        );
        let (_, _, _, unmoved) = step([0.0, 0.0]);
        assert!(unmoved, "an all-skipped minibatch moved the actor");
    }
}
