//! The failure-predicting world model (paper Eq. (wm)): a TD-MPC2-style latent model
//! with seven components — encoder h, latent dynamics d, reward R, value Q (two heads), policy
//! prior π, decoder S and constraint head C — trained with the H-step loss
//!
//! J = Σ_{i=0}^{H−1} λ^i · [c1·CE(R(z_i,a_i), r_i) + c2·CE(Q(z_i,a_i), r_i + γ·Q⁻(z'_{i+1}, π(z'_{i+1})))
//!       + c3·‖d(z_i,a_i) − sg(h(s_{i+1}))‖² + c4·ℓ(C(z_i,a_i), c_i) + c5·‖S(z_i) − s_i‖²],
//!
//! with z_0 = h(s_0), z_{i+1} = d(z_i, a_i) (latent rollout), R and Q as two-hot distributions in
//! symlog space, Q⁻ a Polyak copy of Q, and ℓ the paper's MSE (BCE selectable). The policy prior
//! π(z) is a tanh-Gaussian fitted by likelihood to the demonstrated actions on sg(z_i) (an offline
//! model has no environment to improve it against), and it supplies the TD target's next action.
//!
//! After training, [`WorldModel::constraint_rollout`] estimates
//! C_H = Σ_{i=0}^{H−1} γ_risk^i · C(z_i, a_i) with z_0 = h(s), a_0 the proposed action,
//! a_i = π_task(S(z_i)), z_{i+1} = d(z_i, a_i), batched over rows on an allocation-free path.

mod plan;
mod rollout;
mod sampler;
mod two_hot;

pub use sampler::{SequenceBatch, SequenceSampler};
pub use two_hot::{symexp, symlog, TwoHot};

use dfdx::prelude::*;
use farl_core::{Dataset, Metrics, ObsNormalizer, Policy};
use ndarray::ArrayView2;
use serde::{Deserialize, Serialize};

use crate::dist::TanhGaussian;
use crate::error::{check_dim, ModelError, Result};
use crate::nets::{concat_rows, prepare_obs, prepare_plain, FastCache};
use crate::nn::ops::{concat_cols, slice_cols, stack_rows};
use crate::nn::{
    mat, polyak_update, trace, Activation, Adam, AdamConfig, Dev, Grads, Init, Mat, Mlp, ParamId,
    ParamStore, Tp,
};
use rollout::FastWorldModel;

/// How the constraint head is fitted.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ConstraintLoss {
    /// ‖σ(C) − c‖² (the paper).
    Mse,
    /// Binary cross-entropy on the logit.
    Bce,
}

/// Sizes, loss weights and optimiser of a [`WorldModel`]; [`WorldModelConfig::new`] gives the
/// defaults (TD-MPC2's, at farl's sizes).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorldModelConfig {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width (actions in [−1, 1]).
    pub act_dim: usize,
    /// Latent width, a multiple of `simnorm_group` (default 128).
    pub latent: usize,
    /// Hidden width of every MLP (default 256).
    pub hidden: usize,
    /// Hidden layers of the encoder (default 1).
    pub encoder_layers: usize,
    /// Hidden layers of every other component (default 2).
    pub mlp_layers: usize,
    /// SimNorm group size (default 8).
    pub simnorm_group: usize,
    /// Two-hot atoms for reward and value (default [`TwoHot::DEFAULT`]).
    pub two_hot: TwoHot,
    /// Training horizon H (default 5).
    pub horizon: usize,
    /// Temporal weight λ of the H-step loss (default 0.5).
    pub rho: f32,
    /// Discount γ of the value target (default 0.99).
    pub gamma: f32,
    /// Polyak rate of the target Q (default 0.01).
    pub tau: f32,
    /// c1: weight of the reward CE (default 0.1).
    pub reward_coef: f32,
    /// c2: weight of the value CE (default 0.1).
    pub value_coef: f32,
    /// c3: weight of the latent consistency (default 20).
    pub consistency_coef: f32,
    /// c4: weight of the constraint loss (default 4).
    pub constraint_coef: f32,
    /// c5: weight of the decoder loss (default 1).
    pub decoder_coef: f32,
    /// Weight of the policy prior's likelihood loss (default 0.1).
    pub prior_coef: f32,
    /// Constraint loss (default [`ConstraintLoss::Mse`]).
    pub constraint_loss: ConstraintLoss,
    /// Fraction of training sequences that contain a failure (default 0.3).
    pub failure_fraction: f32,
    /// Default γ_risk of C_H (default 0.9).
    pub gamma_risk: f32,
    /// Optimiser (lr 3e-4, grad-norm 20 as TD-MPC2).
    pub adam: AdamConfig,
    /// Normalises observations; the decoder predicts normalised observations (default none).
    pub normalizer: Option<ObsNormalizer>,
    /// `Some(τ)`: after `fit`, the model takes a Polyak average of its parameters over training
    /// (`avg ← (1 − τ)·avg + τ·θ` each step) instead of the last iterate; `None` (the default):
    /// the last.
    #[serde(default)]
    pub param_ema: Option<f32>,
}

impl WorldModelConfig {
    /// The defaults for the given observation and action widths.
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            latent: 128,
            hidden: 256,
            encoder_layers: 1,
            mlp_layers: 2,
            simnorm_group: 8,
            two_hot: TwoHot::DEFAULT,
            horizon: 5,
            rho: 0.5,
            gamma: 0.99,
            tau: 0.01,
            reward_coef: 0.1,
            value_coef: 0.1,
            consistency_coef: 20.0,
            constraint_coef: 4.0,
            decoder_coef: 1.0,
            prior_coef: 0.1,
            constraint_loss: ConstraintLoss::Mse,
            failure_fraction: 0.3,
            gamma_risk: 0.9,
            adam: AdamConfig::default().lr(3e-4).clip(20.0),
            normalizer: None,
            param_ema: None,
        }
    }
    /// Sets the latent width.
    pub fn latent(mut self, latent: usize) -> Self {
        self.latent = latent;
        self
    }
    /// Sets the hidden width.
    pub fn hidden(mut self, hidden: usize) -> Self {
        self.hidden = hidden;
        self
    }
    /// Sets the horizon H.
    pub fn horizon(mut self, h: usize) -> Self {
        self.horizon = h;
        self
    }
    /// Sets the temporal weight λ of the H-step loss.
    pub fn rho(mut self, rho: f32) -> Self {
        self.rho = rho;
        self
    }
    /// Sets the learning rate.
    pub fn lr(mut self, lr: f32) -> Self {
        self.adam.lr = lr;
        self
    }
    /// Sets the constraint loss.
    pub fn constraint_loss(mut self, l: ConstraintLoss) -> Self {
        self.constraint_loss = l;
        self
    }
    /// Sets the observation normaliser.
    pub fn normalizer(mut self, n: ObsNormalizer) -> Self {
        self.normalizer = Some(n);
        self
    }

    fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(ModelError::Config(format!("world model: {m}")));
        let max = crate::nn::params::MAX_LAYER_WIDTH;
        let sizes = [self.obs_dim, self.act_dim, self.latent, self.hidden];
        if sizes.iter().any(|d| !(1..=max).contains(d)) {
            return bad(&format!(
                "obs_dim, act_dim, latent and hidden must be in 1..={max}"
            ));
        }
        if self.mlp_layers > 64 || self.encoder_layers > 64 || self.two_hot.bins > max {
            return bad(&format!("at most 64 layers and {max} two-hot bins"));
        }
        if self.latent == 0
            || self.simnorm_group == 0
            || !self.latent.is_multiple_of(self.simnorm_group)
        {
            return bad("latent must be a positive multiple of simnorm_group");
        }
        if self.hidden == 0 || self.mlp_layers == 0 || self.encoder_layers == 0 {
            return bad("hidden width and layer counts must be > 0");
        }
        if self.horizon == 0 {
            return bad("horizon must be ≥ 1");
        }
        if self.two_hot.bins < 2 || self.two_hot.vmin >= self.two_hot.vmax {
            return bad("two-hot needs ≥ 2 bins and vmin < vmax");
        }
        if let Some(n) = &self.normalizer {
            check_dim("world-model normaliser mean", self.obs_dim, n.mean.len())?;
            check_dim("world-model normaliser std", self.obs_dim, n.std.len())?;
        }
        Ok(())
    }
}

/// The world model: its fields are its seven components.
pub struct WorldModel {
    cfg: WorldModelConfig,
    store: ParamStore,
    /// h(s) → z.
    encoder: Mlp,
    /// d(z, a) → z′.
    dynamics: Mlp,
    /// R(z, a) → two-hot logits.
    reward: Mlp,
    /// Q_k(z, a) → two-hot logits, k = 1, 2.
    q: [Mlp; 2],
    /// π(z) → (mean, log σ) of a tanh-Gaussian.
    pi: Mlp,
    /// S(z) → normalised s.
    decoder: Mlp,
    /// C(z, a) → constraint logit.
    constraint: Mlp,
    target_store: ParamStore,
    q_target: [Mlp; 2],
    adam: Adam,
    fast: FastCache<FastWorldModel>,
}

/// TD-MPC2's log-std range for the policy prior.
const PRIOR_LOG_STD: (f32, f32) = (-10.0, 2.0);

/// The weighted loss terms' values of one train step (before their coefficients).
#[derive(Clone, Copy, Debug, Default)]
struct LossTerms {
    rew: f32,
    val: f32,
    cons: f32,
    con: f32,
    dec: f32,
    pi: f32,
}

impl LossTerms {
    /// The terms of a batch from those of two parts of it (the row weights are the batch's).
    fn plus(self, o: LossTerms) -> LossTerms {
        LossTerms {
            rew: self.rew + o.rew,
            val: self.val + o.val,
            cons: self.cons + o.cons,
            con: self.con + o.con,
            dec: self.dec + o.dec,
            pi: self.pi + o.pi,
        }
    }
}

/// The loss of one train step being built: the sum of the terms with its tape, and each term's
/// value.
#[derive(Default)]
struct LossSum {
    total: Option<Tensor<Rank0, f32, Dev, Tp>>,
    terms: LossTerms,
}

impl LossSum {
    /// Adds one weighted term to the total.
    fn push(&mut self, term: Tensor<Rank0, f32, Dev, Tp>) {
        self.total = Some(match self.total.take() {
            Some(acc) => acc + term,
            None => term,
        });
    }
}

impl WorldModel {
    /// Builds a seeded world model.
    pub fn new(cfg: WorldModelConfig, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let mut rng = farl_core::rng::rng_from_seed(seed);
        let mut store = ParamStore::new();
        let (l, hdim, a, o) = (cfg.latent, cfg.hidden, cfg.act_dim, cfg.obs_dim);
        let mish = Activation::Mish;
        let init = Init::Orthogonal { gain: 1.0 };
        let encoder = Mlp::builder(o)
            .hidden_n(cfg.encoder_layers, hdim, true, mish)
            .out_ln(l, Activation::Identity)
            .simnorm(cfg.simnorm_group)
            .init(init)
            .build(&mut store, "encoder", &mut rng)?;
        let dynamics = Mlp::builder(l + a)
            .hidden_n(cfg.mlp_layers, hdim, true, mish)
            .out_ln(l, Activation::Identity)
            .simnorm(cfg.simnorm_group)
            .init(init)
            .build(&mut store, "dynamics", &mut rng)?;
        let head = |store: &mut ParamStore,
                    name: &str,
                    inp: usize,
                    out: usize,
                    gain: f32,
                    rng: &mut farl_core::rng::FarlRng| {
            Mlp::builder(inp)
                .hidden_n(cfg.mlp_layers, hdim, true, mish)
                .out(out, Activation::Identity)
                .init(init)
                .out_gain(gain)
                .build(store, name, rng)
        };
        let bins = cfg.two_hot.bins;
        // Reward and value heads start at zero (TD-MPC2), so early targets are neutral.
        let reward = head(&mut store, "reward", l + a, bins, 0.0, &mut rng)?;
        let q = [
            head(&mut store, "q0", l + a, bins, 0.0, &mut rng)?,
            head(&mut store, "q1", l + a, bins, 0.0, &mut rng)?,
        ];
        let pi = head(&mut store, "pi", l, 2 * a, 1.0, &mut rng)?;
        let decoder = head(&mut store, "decoder", l, o, 1.0, &mut rng)?;
        let constraint = head(&mut store, "constraint", l + a, 1, 1.0, &mut rng)?;
        let mut target_store = ParamStore::new();
        let q_target = [
            head(&mut target_store, "q0", l + a, bins, 0.0, &mut rng)?,
            head(&mut target_store, "q1", l + a, bins, 0.0, &mut rng)?,
        ];
        let mut wm = Self {
            adam: Adam::new(cfg.adam),
            cfg,
            store,
            encoder,
            dynamics,
            reward,
            q,
            pi,
            decoder,
            constraint,
            target_store,
            q_target,
            fast: FastCache::new(),
        };
        wm.sync_target(1.0);
        Ok(wm)
    }

    /// The config.
    pub fn config(&self) -> &WorldModelConfig {
        &self.cfg
    }
    /// Online parameters.
    pub fn store(&self) -> &ParamStore {
        &self.store
    }
    /// Online parameters, mutably.
    pub fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }
    /// Target-Q parameters.
    pub fn target_store(&self) -> &ParamStore {
        &self.target_store
    }
    pub(crate) fn stores_mut(&mut self) -> (&mut ParamStore, &mut ParamStore) {
        (&mut self.store, &mut self.target_store)
    }
    fn dev(&self) -> &Dev {
        self.store.dev()
    }

    fn q_ids(&self) -> (Vec<ParamId>, Vec<ParamId>) {
        let online = self.q.iter().flat_map(|m| m.params()).collect();
        let target = self.q_target.iter().flat_map(|m| m.params()).collect();
        (target, online)
    }

    fn sync_target(&mut self, tau: f32) {
        let (t, o) = self.q_ids();
        polyak_update(&mut self.target_store, &t, &self.store, &o, tau);
    }

    /// Normalised observations, row-major.
    fn normalized_obs(&self, obs: &[f32], rows: usize) -> Result<Vec<f32>> {
        let view =
            ArrayView2::from_shape((rows, self.cfg.obs_dim), obs).map_err(|_| ModelError::Dim {
                what: "world-model observations".into(),
                expected: rows * self.cfg.obs_dim,
                got: obs.len(),
            })?;
        let mut v = Vec::new();
        prepare_obs(
            "world model",
            view,
            self.cfg.obs_dim,
            self.cfg.normalizer.as_ref(),
            &mut v,
        )?;
        Ok(v)
    }

    /// Two-hot CE between logits `(R, bins)` and target values, summed over rows with each
    /// row's weight.
    fn two_hot_ce(
        &self,
        logits: Mat<Tp>,
        targets: &[f32],
        weights: &[f32],
    ) -> Tensor<Rank0, f32, Dev, Tp> {
        let rows = targets.len();
        let bins = self.cfg.two_hot.bins;
        let mut th = self.cfg.two_hot.encode_batch(targets);
        for (row, &w) in th.chunks_exact_mut(bins).zip(weights) {
            row.iter_mut().for_each(|p| *p *= w);
        }
        let th = mat(self.dev(), rows, bins, th);
        (logits.log_softmax::<Axis<1>>() * th).sum::<Rank0, _>() * -1.0
    }

    /// Sum over the rows of `x` `(R, n)` with each row's weight, of the mean over its columns.
    fn weighted_mean(&self, x: Mat<Tp>, weights: &[f32]) -> Tensor<Rank0, f32, Dev, Tp> {
        let (rows, n) = *x.shape();
        let m: Vec<f32> = weights
            .iter()
            .flat_map(|&v| std::iter::repeat_n(v, n))
            .collect();
        (x * mat(self.dev(), rows, n, m)).sum::<Rank0, _>() * (1.0 / n as f32)
    }

    /// Decoded Q-values (min over the two target heads) at `(z, a)`, no gradient.
    fn target_q(&self, z: &Mat, a: &Mat) -> Vec<f32> {
        let za = concat_cols(z.clone(), a.clone());
        let bins = self.cfg.two_hot.bins;
        let q0 = self.q_target[0]
            .forward(&self.target_store, za.clone())
            .as_vec();
        let q1 = self.q_target[1].forward(&self.target_store, za).as_vec();
        q0.chunks_exact(bins)
            .zip(q1.chunks_exact(bins))
            .map(|(a, b)| {
                self.cfg
                    .two_hot
                    .decode_logits(a)
                    .min(self.cfg.two_hot.decode_logits(b))
            })
            .collect()
    }

    /// Mean action of the policy prior at `z` (no gradient).
    fn prior_mean(&self, z: &Mat) -> Mat {
        let out = self.pi.forward(&self.store, z.clone());
        let a = self.cfg.act_dim;
        let v = out.as_vec();
        let rows = z.shape().0;
        let m: Vec<f32> = v
            .chunks_exact(2 * a)
            .flat_map(|r| r[..a].iter().map(|x| x.tanh()))
            .collect();
        mat(self.dev(), rows, a, m)
    }

    /// Floating-point operations of the weight products of one [`WorldModel::train_step`] on
    /// `batch` sequences: the trained components forward and backward (3 products each), the
    /// targets' encoder, prior and target-Q forward. Dividing by a GEMM rate gives the time the
    /// step needs at that rate, the bound its other work is measured against.
    pub fn train_step_flops(&self, batch: usize) -> f64 {
        let rows = (self.cfg.horizon * batch) as f64;
        let macs = |m: &Mlp| m.macs_per_row() as f64;
        let trained = macs(&self.encoder) * batch as f64
            + rows
                * (macs(&self.dynamics)
                    + macs(&self.decoder)
                    + macs(&self.pi)
                    + macs(&self.reward)
                    + macs(&self.q[0])
                    + macs(&self.q[1])
                    + macs(&self.constraint));
        let targets = rows
            * (macs(&self.encoder)
                + macs(&self.pi)
                + macs(&self.q_target[0])
                + macs(&self.q_target[1]));
        2.0 * (3.0 * trained + targets)
    }

    /// One gradient step of the H-step loss on a batch; returns the loss terms.
    ///
    /// The latent rollout z_{t+1} = d(z_t, a_t) runs step by step; every head then runs once on
    /// the H steps' rows stacked (time-major, as the batch stores them), each row weighted by
    /// λ^t/H over the unmasked rows of its step in the whole batch. The two
    /// halves of the batch's sequences take their forward and backward passes on two threads of
    /// rayon's pool (one after the other on one), and their gradients add up to the batch's:
    /// the step-by-step loss of the whole batch, summed in another order, the same numbers
    /// whatever the number of threads.
    pub fn train_step(&mut self, batch: &SequenceBatch) -> Result<Metrics> {
        self.check_batch(batch)?;
        let weights = step_weights(batch, self.cfg.rho);
        let half = batch.batch.div_ceil(2);
        // A batch of one sequence has no second half to hand to the other thread.
        let (first, second) = if half < batch.batch {
            let (first, second) = rayon::join(
                || self.part_gradients(batch, &weights, 0..half),
                || self.part_gradients(batch, &weights, half..batch.batch),
            );
            (first, Some(second))
        } else {
            (self.part_gradients(batch, &weights, 0..half), None)
        };
        let (mut grads, mut total, mut terms) = first?;
        if let Some(second) = second {
            let (mut g, t, more) = second?;
            self.store.add_grads(&mut grads, &mut g);
            total += t;
            terms = terms.plus(more);
        }
        self.step_on(grads, total, terms, batch)
    }

    /// The gradients of the loss over the sequences `range` of `batch` (with the whole batch's
    /// row weights `weights`), the loss's value and its terms.
    fn part_gradients(
        &self,
        batch: &SequenceBatch,
        weights: &[f32],
        range: std::ops::Range<usize>,
    ) -> Result<(Grads, f32, LossTerms)> {
        let part = batch.sequences(range.clone());
        let part_weights = sampler::step_rows(weights, batch.batch, 1, batch.horizon, range);
        let sum = self.loss(&part, &part_weights)?;
        let loss = sum.total.ok_or_else(|| ModelError::Data {
            what: "world-model training".into(),
            reason: "a horizon of 0 has no loss".into(),
        })?;
        let value = loss.array();
        if !value.is_finite() {
            return Err(ModelError::Data {
                what: "world-model training".into(),
                reason: format!("loss became {value}"),
            });
        }
        Ok((loss.backward(), value, sum.terms))
    }

    /// The H-step loss of `batch` with per-row weights `weights` (time-major, as the batch).
    fn loss(&self, batch: &SequenceBatch, weights: &[f32]) -> Result<LossSum> {
        let c = &self.cfg;
        let (b, h, od, ad) = (batch.batch, c.horizon, c.obs_dim, c.act_dim);
        let dev = self.dev().clone();
        let norm = self.normalized_obs(&batch.obs, (h + 1) * b)?;
        let obs_steps = mat(&dev, h * b, od, norm[..h * b * od].to_vec());
        let obs_next = mat(&dev, h * b, od, norm[b * od..].to_vec());
        let acts = mat(&dev, h * b, ad, batch.actions.clone());
        let (next_z, td) = self.targets(batch, obs_next);
        let first = mat(&dev, b, od, norm[..b * od].to_vec());
        let (z_steps, z_predicted) = self.latent_rollout(first, batch);
        let mut sum = LossSum::default();
        // d(z_t, a_t) ≈ sg(h(s_{t+1})): the rollout's tape (encoder, dynamics) ends here.
        let cons = self.weighted_mean((z_predicted - next_z).square(), weights);
        sum.terms.cons = cons.array();
        sum.push(cons * c.consistency_coef);
        self.decoder_and_prior_losses(&z_steps, &obs_steps, &acts, weights, &mut sum);
        let za = concat_cols(z_steps, acts);
        self.latent_head_losses(za, batch, &td, weights, &mut sum);
        Ok(sum)
    }

    /// z_0 = h(s_0), z_{t+1} = d(z_t, a_t) for t < H. Returns z_0..z_{H−1} stacked (each step on
    /// an empty tape: their gradients reach the rollout through the shared tensors) and
    /// z_1..z_H stacked with the rollout's whole tape.
    fn latent_rollout(&self, first_obs: Mat, batch: &SequenceBatch) -> (Mat<Tp>, Mat<Tp>) {
        let (b, ad) = (batch.batch, self.cfg.act_dim);
        let mut z = self.encoder.forward(&self.store, trace(first_obs));
        let (mut steps, mut predicted) = (Vec::new(), Vec::new());
        for t in 0..self.cfg.horizon {
            steps.push(z.with_empty_tape());
            let a_t = mat(self.dev(), b, ad, batch.actions_at(t).to_vec());
            let z_next = self.dynamics.forward(&self.store, concat_cols(z, a_t));
            z = z_next.with_empty_tape();
            predicted.push(z_next);
        }
        (stack_rows(steps), stack_rows(predicted))
    }

    /// Refuses a batch of other sizes than the model's, or with malformed actions.
    fn check_batch(&self, batch: &SequenceBatch) -> Result<()> {
        let c = &self.cfg;
        check_dim("sequence horizon", c.horizon, batch.horizon)?;
        check_dim("sequence obs width", c.obs_dim, batch.obs_dim)?;
        check_dim("sequence action width", c.act_dim, batch.act_dim)?;
        batch.validate()?;
        let (h, b, ad) = (c.horizon, batch.batch, c.act_dim);
        let actions =
            ArrayView2::from_shape((h * b, ad), &batch.actions).map_err(|_| ModelError::Dim {
                what: "sequence actions".into(),
                expected: h * b * ad,
                got: batch.actions.len(),
            })?;
        prepare_plain("sequence actions", actions, ad, &mut Vec::new())?;
        Ok(())
    }

    /// Targets without gradient, over the stacked steps: sg(h(s_{t+1})) and the TD target
    /// r_t + γ·Q⁻(z'_{t+1}, π(z'_{t+1})) (r_t alone where the episode terminated).
    fn targets(&self, batch: &SequenceBatch, obs_next: Mat) -> (Mat, Vec<f32>) {
        let gamma = self.cfg.gamma;
        let next_z = self.encoder.forward(&self.store, obs_next);
        let a_next = self.prior_mean(&next_z);
        let qn = self.target_q(&next_z, &a_next);
        let td = batch
            .rewards
            .iter()
            .zip(&batch.terminated)
            .zip(&qn)
            .map(|((&r, &done), &q)| r + if done { 0.0 } else { gamma * q })
            .collect();
        (next_z, td)
    }

    /// S(z_t) ≈ s_t and π(sg(z_t)) ≈ a_t (the likelihood of the demonstrated action).
    fn decoder_and_prior_losses(
        &self,
        z: &Mat<Tp>,
        obs: &Mat,
        acts: &Mat,
        weights: &[f32],
        sum: &mut LossSum,
    ) {
        let c = &self.cfg;
        let (rows, ad) = (obs.shape().0, c.act_dim);
        let dec = self.decoder.forward(&self.store, z.with_empty_tape());
        let dec_loss = self.weighted_mean((dec - obs.clone()).square(), weights);
        sum.terms.dec = dec_loss.array();
        sum.push(dec_loss * c.decoder_coef);
        let z_sg = trace(mat(self.dev(), rows, c.latent, z.as_vec()));
        let out = self.pi.forward(&self.store, z_sg);
        let mean = slice_cols(out.with_empty_tape(), 0, ad);
        let raw = slice_cols(out, ad, 2 * ad);
        let (lo, hi) = PRIOR_LOG_STD;
        let log_std = (raw.tanh() + 1.0) * (0.5 * (hi - lo)) + lo;
        let pi_loss = -self.weighted_mean(TanhGaussian { mean, log_std }.log_prob(acts), weights);
        sum.terms.pi = pi_loss.array();
        sum.push(pi_loss * c.prior_coef);
    }

    /// The heads on (z_t, a_t): R ≈ r_t, each Q_k ≈ the TD target `td`, C ≈ c_t. `za` brings the
    /// tape of the stacked latents, which ends in the constraint term.
    fn latent_head_losses(
        &self,
        za: Mat<Tp>,
        batch: &SequenceBatch,
        td: &[f32],
        weights: &[f32],
        sum: &mut LossSum,
    ) {
        let c = &self.cfg;
        let r_logits = self.reward.forward(&self.store, za.with_empty_tape());
        let rl = self.two_hot_ce(r_logits, &batch.rewards, weights);
        sum.terms.rew = rl.array();
        sum.push(rl * c.reward_coef);
        for qk in &self.q {
            let ql = self.two_hot_ce(qk.forward(&self.store, za.with_empty_tape()), td, weights);
            sum.terms.val += ql.array() / 2.0;
            sum.push(ql * (c.value_coef / 2.0));
        }
        let rows = za.shape().0;
        let logit = self.constraint.forward(&self.store, za);
        let target = mat(self.dev(), rows, 1, batch.costs.clone());
        let cl = match c.constraint_loss {
            ConstraintLoss::Mse => self.weighted_mean((logit.sigmoid() - target).square(), weights),
            ConstraintLoss::Bce => self.weighted_mean(bce_with_logits(logit, target), weights),
        };
        sum.terms.con = cl.array();
        sum.push(cl * c.constraint_coef);
    }

    /// Steps the optimiser on the batch's gradients and reports the loss and its terms.
    fn step_on(
        &mut self,
        mut grads: Grads,
        total: f32,
        terms: LossTerms,
        batch: &SequenceBatch,
    ) -> Result<Metrics> {
        let stats = self.adam.step(&mut self.store, &mut grads);
        self.sync_target(self.cfg.tau);
        Ok(Metrics::new()
            .with("loss/total", total as f64)
            .with("loss/reward", terms.rew as f64)
            .with("loss/value", terms.val as f64)
            .with("loss/consistency", terms.cons as f64)
            .with("loss/constraint", terms.con as f64)
            .with("loss/decoder", terms.dec as f64)
            .with("loss/prior", terms.pi as f64)
            .with("grad_norm", stats.grad_norm as f64)
            .with("batch/cost_fraction", batch.cost_fraction() as f64))
    }

    /// Trains for `steps` steps of `batch_size` sequences from `data` (failure-oversampled,
    /// sampling seeded by `seed`); returns the metrics of the last step plus the mean total loss
    /// over the last 10% of steps.
    pub fn fit(
        &mut self,
        data: &Dataset,
        steps: usize,
        batch_size: usize,
        seed: u64,
    ) -> Result<Metrics> {
        check_dim("dataset obs width", self.cfg.obs_dim, data.obs_dim())?;
        check_dim("dataset action width", self.cfg.act_dim, data.act_dim())?;
        let mut sampler =
            SequenceSampler::new(data, self.cfg.horizon, self.cfg.failure_fraction, seed)?;
        let mut last = Metrics::new();
        let tail = (steps / 10).max(1);
        let mut tail_sum = 0.0;
        let mut average = self.cfg.param_ema.map(|tau| (tau, self.store.clone()));
        for s in 0..steps {
            let b = sampler.sample(batch_size);
            last = self.train_step(&b)?;
            if let Some((tau, avg)) = average.as_mut() {
                avg.polyak_from(&self.store, *tau)?;
            }
            if s + tail >= steps {
                tail_sum += last.get("loss/total").unwrap_or(0.0);
            }
        }
        if let Some((_, avg)) = average {
            self.store.copy_from_store(&avg)?;
        }
        last.insert(
            "loss/total_tail_mean",
            tail_sum / tail.min(steps).max(1) as f64,
        );
        Ok(last)
    }

    fn fast_with<R>(&self, f: impl FnOnce(&mut FastWorldModel) -> R) -> R {
        self.fast
            .with(self.store.version(), || FastWorldModel::new(self), f)
    }

    /// Takes an inference copy out for work that keeps state in it across calls (a C_H
    /// rollout); threads rolling out at once each take their own.
    fn fast_take(&self) -> FastWorldModel {
        self.fast
            .take(self.store.version(), || FastWorldModel::new(self))
    }

    fn fast_put_back(&self, copy: FastWorldModel) {
        self.fast.put_back(self.store.version(), copy)
    }

    /// One-step constraint probabilities C(h(s), a) per row (fast path).
    pub fn predict_constraint(
        &self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
    ) -> Result<Vec<f32>> {
        let mut out = vec![0.0; obs.nrows()];
        rollout::ensemble_constraint_rollout(
            std::slice::from_ref(self),
            obs,
            actions,
            None,
            1,
            1.0,
            &mut out,
        )?;
        Ok(out)
    }

    /// S(h(s)) in raw observation space, row-major (fast path).
    pub fn reconstruct(&self, obs: ArrayView2<'_, f32>) -> Result<Vec<f32>> {
        self.fast_with(|f| f.reconstruct(self, obs))
    }

    /// C_H per row: rolls the latent model H steps from each (s, a) with later actions from
    /// `task_policy` on decoded states (its `act_batch` in `Mean` mode; a
    /// [`GaussianPolicy`](crate::GaussianPolicy) takes its own fast path) and sums γ_risk^i · C(z_i, a_i).
    pub fn constraint_rollout(
        &self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
        task_policy: &dyn Policy,
        horizon: usize,
        gamma_risk: f32,
    ) -> Result<Vec<f32>> {
        let mut out = vec![0.0; obs.nrows()];
        self.constraint_rollout_into(obs, actions, task_policy, horizon, gamma_risk, &mut out)?;
        Ok(out)
    }

    /// [`WorldModel::constraint_rollout`] into a caller buffer (no allocation once warm).
    pub fn constraint_rollout_into(
        &self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
        task_policy: &dyn Policy,
        horizon: usize,
        gamma_risk: f32,
        out: &mut [f32],
    ) -> Result<()> {
        ensemble_constraint_rollout_into(
            std::slice::from_ref(self),
            obs,
            actions,
            task_policy,
            horizon,
            gamma_risk,
            out,
        )
    }
}

/// C_H of an ensemble: the mean of the members' [`WorldModel::constraint_rollout`], for world
/// models trained on the same data with different seeds (averaging counters one model's
/// overfitting of its few training failures; docs/notes.md). The task policy acts once per step
/// on all members' decoded states stacked. The members' buffers are reused: no allocation once
/// warm.
pub fn ensemble_constraint_rollout_into(
    members: &[WorldModel],
    obs: ArrayView2<'_, f32>,
    actions: ArrayView2<'_, f32>,
    task_policy: &dyn Policy,
    horizon: usize,
    gamma_risk: f32,
    out: &mut [f32],
) -> Result<()> {
    for m in members {
        check_dim(
            "task policy obs width",
            m.cfg.obs_dim,
            task_policy.obs_dim(),
        )?;
        check_dim(
            "task policy action width",
            m.cfg.act_dim,
            task_policy.act_dim(),
        )?;
    }
    rollout::ensemble_constraint_rollout(
        members,
        obs,
        actions,
        Some(task_policy),
        horizon,
        gamma_risk,
        out,
    )
}

/// Each stacked row's weight in the H-step loss: λ^t/H over the unmasked rows of its step t, 0 on
/// padding, so a weighted sum over the rows is Σ_t λ^t/H · (mean over step t's rows).
fn step_weights(batch: &SequenceBatch, rho: f32) -> Vec<f32> {
    let h = batch.horizon;
    (0..h)
        .flat_map(|t| {
            let mask = batch.mask_at(t);
            let w = rho.powi(t as i32) / h as f32 / valid(mask);
            mask.iter().map(move |&m| m * w)
        })
        .collect()
}

/// Number of unmasked rows (at least 1, so an all-padding step contributes 0, not NaN).
fn valid(mask: &[f32]) -> f32 {
    mask.iter().sum::<f32>().max(1.0)
}

pub(crate) fn concat_into(a: &[f32], ca: usize, b: &[f32], cb: usize, out: &mut Vec<f32>) {
    concat_rows(a, ca, b, cb, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `rows` normalised observations as a matrix.
    fn obs_mat(wm: &WorldModel, obs: &[f32], rows: usize) -> Result<Mat> {
        let v = wm.normalized_obs(obs, rows)?;
        Ok(mat(wm.dev(), rows, wm.cfg.obs_dim, v))
    }

    #[test]
    fn fast_path_matches_tape_forward() {
        let norm = ObsNormalizer {
            mean: vec![0.5, -0.2, 0.0],
            std: vec![2.0, 0.5, 1.0],
        };
        let cfg = WorldModelConfig::new(3, 2)
            .latent(16)
            .hidden(32)
            .normalizer(norm.clone());
        let wm = WorldModel::new(cfg, 1).unwrap();
        let obs = ndarray::Array2::from_shape_fn((5, 3), |(r, c)| {
            (r as f32 - 2.0) * 0.3 + c as f32 * 0.1
        });
        let acts = ndarray::Array2::from_shape_fn((5, 2), |(r, c)| ((r + c) as f32 * 0.37).sin());
        let x = obs_mat(&wm, obs.as_slice().unwrap(), 5).unwrap();
        let z = wm.encoder.forward(&wm.store, x);
        let dec = wm.decoder.forward(&wm.store, z.clone()).as_vec();
        let fast = wm.reconstruct(obs.view()).unwrap();
        for (i, (f, d)) in fast.iter().zip(&dec).enumerate() {
            let raw = d * norm.std[i % 3] + norm.mean[i % 3];
            assert!(
                (f - raw).abs() < 1e-4,
                "decoder[{i}] fast {f} vs tape {raw}"
            );
        }
        let a = mat(wm.dev(), 5, 2, acts.iter().copied().collect());
        let logit = wm.constraint.forward(&wm.store, concat_cols(z, a)).as_vec();
        let c = wm.predict_constraint(obs.view(), acts.view()).unwrap();
        for (p, l) in c.iter().zip(&logit) {
            assert!((p - 1.0 / (1.0 + (-l).exp())).abs() < 1e-5);
        }
    }

    #[test]
    fn an_object_fallen_off_the_table_reaches_the_model_clamped() {
        // Object z rests at 0.02 in the offline data (std at the floor); a fallen puck reads −37.
        let norm = ObsNormalizer {
            mean: vec![0.02, 0.5, 0.0],
            std: vec![ObsNormalizer::MIN_STD, 0.1, 1.0],
        };
        let cfg = WorldModelConfig::new(3, 2)
            .latent(16)
            .hidden(32)
            .normalizer(norm);
        let wm = WorldModel::new(cfg, 2).unwrap();
        let fallen = ndarray::array![[-37.0f32, 0.6, 0.1]];
        let at_clip = ndarray::array![[
            0.02 - ObsNormalizer::CLIP * ObsNormalizer::MIN_STD,
            0.6,
            0.1
        ]];
        let x = obs_mat(&wm, fallen.as_slice().unwrap(), 1)
            .unwrap()
            .as_vec();
        assert!(x.iter().all(|v| v.abs() <= ObsNormalizer::CLIP), "{x:?}");
        let (za, zb) = (
            wm.encode_latent(fallen.view()).unwrap(),
            wm.encode_latent(at_clip.view()).unwrap(),
        );
        for (a, b) in za.iter().zip(&zb) {
            assert!((a - b).abs() < 1e-5, "latent {a} vs {b}");
        }
    }

    #[test]
    fn planning_steps_match_tape_forward() {
        let cfg = WorldModelConfig::new(3, 2).latent(16).hidden(32);
        let mut wm = WorldModel::new(cfg, 4).unwrap();
        // The reward and Q heads start with zero output weights: give them some.
        for head in [&wm.reward, &wm.q[0], &wm.q[1]] {
            let w = head.layers.last().unwrap().w;
            let n = wm.store.values(w).len();
            let vals: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin() * 0.3).collect();
            wm.store.set_values(w, &vals).unwrap();
        }
        let rows = 5;
        let obs = ndarray::Array2::from_shape_fn((rows, 3), |(r, c)| {
            (r as f32 - 2.0) * 0.3 + c as f32 * 0.1
        });
        let acts: Vec<f32> = (0..rows * 2).map(|i| (i as f32 * 0.9).sin()).collect();
        let z = wm.encode_latent(obs.view()).unwrap();
        let (zn, rew, con) = wm.latent_step(&z, &acts, rows).unwrap();
        let v = wm.latent_value(&z, rows).unwrap();

        let x = obs_mat(&wm, obs.as_slice().unwrap(), rows).unwrap();
        let zt = wm.encoder.forward(&wm.store, x);
        let close = |a: &[f32], b: &[f32], what: &str| {
            assert_eq!(a.len(), b.len(), "{what} length");
            for (i, (p, q)) in a.iter().zip(b).enumerate() {
                assert!(
                    (p - q).abs() < 1e-4 * (1.0 + q.abs()),
                    "{what}[{i}]: fast {p} vs tape {q}"
                );
            }
        };
        close(&z, &zt.as_vec(), "latent");
        let za = concat_cols(zt.clone(), mat(wm.dev(), rows, 2, acts.clone()));
        close(
            &zn,
            &wm.dynamics.forward(&wm.store, za.clone()).as_vec(),
            "dynamics",
        );
        let th = &wm.cfg.two_hot;
        let r_tape: Vec<f32> = wm
            .reward
            .forward(&wm.store, za.clone())
            .as_vec()
            .chunks_exact(th.bins)
            .map(|l| th.decode_logits(l))
            .collect();
        assert!(
            r_tape.iter().any(|r| r.abs() > 1e-3),
            "reward head still zero"
        );
        close(&rew, &r_tape, "reward");
        let c_tape: Vec<f32> = wm
            .constraint
            .forward(&wm.store, za)
            .as_vec()
            .iter()
            .map(|l| 1.0 / (1.0 + (-l).exp()))
            .collect();
        close(&con, &c_tape, "constraint");
        let pi = wm.pi.forward(&wm.store, zt.clone()).as_vec();
        let a_pi: Vec<f32> = (0..rows)
            .flat_map(|r| {
                pi[r * 4..r * 4 + 2]
                    .iter()
                    .map(|m| m.tanh())
                    .collect::<Vec<_>>()
            })
            .collect();
        let zq = concat_cols(zt, mat(wm.dev(), rows, 2, a_pi));
        let mut v_tape = vec![0.0f32; rows];
        for q in &wm.q {
            for (o, l) in v_tape.iter_mut().zip(
                q.forward(&wm.store, zq.clone())
                    .as_vec()
                    .chunks_exact(th.bins),
            ) {
                *o += 0.5 * th.decode_logits(l);
            }
        }
        close(&v, &v_tape, "value");
    }

    /// A batch of `batch` random sequences whose first `padded` sequences end after one step
    /// (mask 0 after it), so the steps' row counts differ from one half of the batch to the other.
    fn uneven_batch(batch: usize, padded: usize) -> SequenceBatch {
        let (obs, act, h) = (6, 2, 4);
        let mut rng = farl_core::rng::rng_from_seed(9);
        let mut rv = |n: usize, scale: f32| -> Vec<f32> {
            (0..n)
                .map(|_| rand::Rng::gen_range(&mut rng, -scale..scale))
                .collect()
        };
        SequenceBatch {
            batch,
            horizon: h,
            obs_dim: obs,
            act_dim: act,
            obs: rv((h + 1) * batch * obs, 1.0),
            actions: rv(h * batch * act, 0.8),
            rewards: rv(h * batch, 1.0),
            costs: (0..h * batch).map(|i| (i % 5 == 0) as u8 as f32).collect(),
            terminated: vec![false; h * batch],
            mask: (0..h * batch)
                .map(|i| {
                    if i >= batch && i % batch < padded {
                        0.0
                    } else {
                        1.0
                    }
                })
                .collect(),
        }
    }

    fn small_model() -> WorldModel {
        let cfg = WorldModelConfig::new(6, 2).latent(16).hidden(32).horizon(4);
        WorldModel::new(cfg, 4).unwrap()
    }

    #[test]
    fn a_train_step_is_the_same_on_one_thread_and_on_two() {
        let batch = uneven_batch(10, 3);
        let step_on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut wm = small_model();
            let m = pool.install(|| wm.train_step(&batch)).unwrap();
            (m.get("loss/total").unwrap(), wm.store().flat())
        };
        let (one, two) = (step_on(1), step_on(2));
        assert_eq!(one.0, two.0);
        assert!(one.1 == two.1, "parameters differ after one step");
    }

    #[test]
    fn a_multi_step_rollout_of_no_rows_rates_nothing() {
        let wm = small_model();
        let policy =
            crate::GaussianPolicy::new(crate::GaussianPolicyConfig::new(6, 2).hidden(&[8]), 1);
        let (obs, actions) = (
            ndarray::Array2::<f32>::zeros((0, 6)),
            ndarray::Array2::<f32>::zeros((0, 2)),
        );
        let mut out: [f32; 0] = [];
        ensemble_constraint_rollout_into(
            std::slice::from_ref(&wm),
            obs.view(),
            actions.view(),
            &policy,
            4,
            0.9,
            &mut out,
        )
        .unwrap();
    }

    #[test]
    fn a_batch_of_one_sequence_trains() {
        let batch = uneven_batch(1, 0);
        let metrics = small_model().train_step(&batch).unwrap();
        assert!(metrics.get("loss/total").unwrap().is_finite());
    }

    #[test]
    fn a_batch_split_in_halves_trains_as_the_whole_batch_in_one_piece() {
        // The padded sequences all sit in the first half, so a half that weighed its rows by its
        // own row counts would give a different loss and gradient.
        let batch = uneven_batch(10, 4);
        let (mut split, mut whole) = (small_model(), small_model());
        let from_halves = split.train_step(&batch).unwrap();
        let weights = step_weights(&batch, whole.cfg.rho);
        let (grads, total, terms) = whole
            .part_gradients(&batch, &weights, 0..batch.batch)
            .unwrap();
        let in_one_piece = whole.step_on(grads, total, terms, &batch).unwrap();
        for key in [
            "loss/total",
            "loss/reward",
            "loss/consistency",
            "loss/decoder",
            "grad_norm",
        ] {
            let (x, y) = (
                from_halves.get(key).unwrap(),
                in_one_piece.get(key).unwrap(),
            );
            assert!(
                (x - y).abs() <= 1e-5 * x.abs().max(1e-3),
                "{key}: {x} vs {y}"
            );
        }
    }
}
