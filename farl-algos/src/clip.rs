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
use farl_models::nn::{trace, Adam, Dev, Grads, Mat, Tp};
use ndarray::{ArrayView2, Axis};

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

impl<'a> ActorBatch<'a> {
    /// The first `ceil(rows / 2)` rows and the rest.
    pub fn halves(&self) -> (ActorBatch<'a>, ActorBatch<'a>) {
        let rows = self.rows.len();
        let mid = rows.div_ceil(2);
        let ad = self.actions.len() / rows.max(1);
        let (obs_a, obs_b) = self.obs.split_at(Axis(0), mid);
        let (rows_a, rows_b) = self.rows.split_at(mid);
        let (act_a, act_b) = self.actions.split_at(mid * ad);
        let (lp_a, lp_b) = self.old_log_probs.split_at(mid);
        let (adv_a, adv_b) = self.advantages.split_at(mid);
        let (w_a, w_b) = self.weights.split_at(mid);
        (
            ActorBatch {
                rows: rows_a,
                obs: obs_a,
                actions: act_a,
                old_log_probs: lp_a,
                advantages: adv_a,
                weights: w_a,
            },
            ActorBatch {
                rows: rows_b,
                obs: obs_b,
                actions: act_b,
                old_log_probs: lp_b,
                advantages: adv_b,
                weights: w_b,
            },
        )
    }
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
        Self::part(dev, w, w.iter().sum())
    }

    /// Weights `w` of one part of a minibatch whose weights sum to `count`: the parts' means
    /// add up to the minibatch's.
    pub fn part(dev: &Dev, w: &[f32], count: f32) -> Self {
        Self {
            col: dev.tensor_from_vec(w.to_vec(), (w.len(), 1)),
            rows: w.len(),
            count,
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
    let weights = RowWeights::new(actor.dev(), batch.weights);
    let (loss, part) = part_loss(actor, batch, clip, ent_coef, &weights, 1.0, penalty)?;
    let mut grads = loss.backward();
    adam.step(actor.store_mut(), &mut grads);
    Ok(StepStats {
        loss: part.value,
        policy: PolicyStats::new(&part.log_ratios, batch.weights, clip, part.entropy),
    })
}

/// [`actor_step`] without a penalty term, the minibatch's two halves taking their forward and
/// backward passes on two threads of rayon's pool (one after the other on one). Every term is
/// weighted by the whole minibatch's row counts, so the halves' gradients add up to the
/// minibatch's: the same step summed in another order, the same numbers whatever the number of
/// threads. (A penalty such as P3O's is not a sum over rows, so it takes [`actor_step`].)
pub fn actor_step_halves(
    actor: &mut GaussianPolicy,
    adam: &mut Adam,
    batch: &ActorBatch<'_>,
    clip: f32,
    ent_coef: f32,
) -> Result<StepStats> {
    let rows = batch.rows.len();
    if rows < 2 {
        return actor_step(actor, adam, batch, clip, ent_coef, None);
    }
    let (first, second) = batch.halves();
    let count: f32 = batch.weights.iter().sum();
    let pi = &*actor;
    let half = |part: &ActorBatch<'_>| -> Result<(PartStats, Grads)> {
        let weights = RowWeights::part(pi.dev(), part.weights, count);
        let share = part.rows.len() as f32 / rows as f32;
        let (loss, stats) = part_loss(pi, part, clip, ent_coef, &weights, share, None)?;
        Ok((stats, loss.backward()))
    };
    let (a, b) = rayon::join(|| half(&first), || half(&second));
    let ((mut a, mut grads), (b, mut more)) = (a?, b?);
    actor.store().add_grads(&mut grads, &mut more);
    adam.step(actor.store_mut(), &mut grads);
    a.log_ratios.extend_from_slice(&b.log_ratios);
    Ok(StepStats {
        loss: a.value + b.value,
        policy: PolicyStats::new(&a.log_ratios, batch.weights, clip, a.entropy + b.entropy),
    })
}

/// What the loss of one part of a minibatch (all of it, or a half) reports: its value, its rows'
/// log-ratios and its share of the mean entropy.
struct PartStats {
    value: f32,
    log_ratios: Vec<f32>,
    entropy: f32,
}

/// The loss of `batch`: the surrogate under row weights `weights`, the entropy bonus on its mean
/// entropy scaled by `share` (its rows' fraction of the minibatch's), and the penalty, if any.
fn part_loss(
    actor: &GaussianPolicy,
    batch: &ActorBatch<'_>,
    clip: f32,
    ent_coef: f32,
    weights: &RowWeights,
    share: f32,
    penalty: Option<&mut (dyn RatioPenalty + '_)>,
) -> Result<(Loss, PartStats)> {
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
    let surrogate = clip_loss(ratio, col(batch.advantages), clip, weights);
    let ent_mean = ent.mean() * share;
    let entropy = ent_mean.array();
    let mut loss = surrogate - ent_mean * ent_coef;
    if let (Some(p), Some(r)) = (penalty, penalty_ratio) {
        loss = loss + p.penalty(r, batch, weights);
    }
    let stats = PartStats {
        value: loss.array(),
        log_ratios,
        entropy,
    };
    Ok((loss, stats))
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

    #[test]
    fn a_step_on_halves_is_the_whole_minibatch_step_on_any_number_of_threads() {
        let obs = ndarray::array![
            [0.3f32, 1.0],
            [-0.4, 0.2],
            [0.9, -0.7],
            [0.1, 0.1],
            [-1.0, 0.5]
        ];
        let actions = [0.8f32, -0.8, 0.3, 0.0, -0.2, 0.6, 0.5, 0.1, -0.9, 0.4];
        let advantages = [1.0f32, -0.5, 2.0, 0.3, -1.5];
        let weights = [1.0f32, 0.0, 1.0, 1.0, 1.0];
        let cfg = GaussianPolicyConfig::new(2, 2).hidden(&[8]);
        // Old log-probs of a slightly different policy, so some ratios leave the clip range.
        let old: Vec<f32> = GaussianPolicy::new(cfg.clone(), 7)
            .log_probs(
                obs.view(),
                ndarray::ArrayView2::from_shape((5, 2), &actions).unwrap(),
            )
            .unwrap();
        let batch = ActorBatch {
            rows: &[4, 1, 3, 0, 2],
            obs: obs.view(),
            actions: &actions,
            old_log_probs: &old,
            advantages: &advantages,
            weights: &weights,
        };
        let run = |halves: bool, threads: usize| {
            let mut actor = GaussianPolicy::new(cfg.clone(), 5);
            let mut adam = Adam::new(AdamConfig::default().lr(1e-2));
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let stats = pool.install(|| {
                (0..3)
                    .map(|_| match halves {
                        true => actor_step_halves(&mut actor, &mut adam, &batch, 0.1, 0.05),
                        false => actor_step(&mut actor, &mut adam, &batch, 0.1, 0.05, None),
                    })
                    .collect::<Result<Vec<_>>>()
                    .unwrap()
            });
            (stats, actor.store().flat())
        };
        let (whole, whole_params) = run(false, 1);
        let (split, split_params) = run(true, 2);
        let close = |a: f32, b: f32| (a - b).abs() <= 1e-5 * (1.0 + a.abs());
        for (w, s) in whole.iter().zip(&split) {
            assert!(close(w.loss, s.loss), "{w:?} vs {s:?}");
            assert!(
                close(w.policy.approx_kl, s.policy.approx_kl),
                "{w:?} vs {s:?}"
            );
            assert!(close(w.policy.entropy, s.policy.entropy), "{w:?} vs {s:?}");
            assert_eq!(w.policy.clip_frac, s.policy.clip_frac);
        }
        assert!(
            whole[2].policy.clip_frac > 0.0,
            "a ratio left the clip range"
        );
        let moved = |p: &[f32]| p.iter().zip(&whole_params).any(|(a, b)| a != b);
        assert!(moved(&GaussianPolicy::new(cfg.clone(), 5).store().flat()));
        for (a, b) in whole_params.iter().zip(&split_params) {
            assert!(close(*a, *b), "{a} vs {b}");
        }
        // The split, not the threads, decides the numbers.
        assert_eq!(run(true, 1), (split, split_params));
    }
}
