//! Uni-O4's offline phase, used for both the task policy (task demos) and the recovery policy
//! (recovery demos). Top to bottom, one stage function each:
//! 1. V(s) fitted to discounted Monte-Carlo returns; Q(s, a) (twin) by SARSA targets
//!    r + γ·Q'(s', a') with a Polyak target;
//! 2. an ensemble of Gaussian policies behaviour-cloned with the diversity term
//!    −log π_i(a|s) − α·(log π_i(a|s) − max_j log π_j(a|s)) (max over members, not differentiated),
//!    the members' steps on the cores;
//! 3. a dynamics ensemble for off-policy evaluation (OPE);
//! 4. per member, PPO-clip improvement (online PPO's actor step, [`crate::clip::actor_step`]) on
//!    actions sampled from π_old with A = Q(s,a) − V(s) normalised, clip and lr decayed to 0;
//!    every `ope_every` updates the candidate is scored by OPE (rollouts in the dynamics ensemble
//!    from dataset states, score = mean Q(s, π(s))) and π_old advances only if the score improved;
//!    the members run on the cores, each drawing from a random stream of its own;
//! 5. hand-over of the member with the best OPE score. Every member comes back too, with its
//!    score, so a caller with an env can pick by a short real evaluation instead (`farl
//!    pretrain` does: OPE did not rank the members by their real return, see docs/notes.md).
//!
//! Rewards are scaled by `reward_scale` (0.1, as online PPO) so the V handed to PPO is on its scale.

use dfdx::prelude::*;
use farl_core::rng::{derive_seed, rng_from_seed, FarlRng};
use farl_core::{ActMode, Dataset, Error, Metrics, ObsNormalizer, Policy, Result};
use farl_models::nn::{polyak_update, trace, Adam, AdamConfig, Mat, Tp};
use farl_models::{
    DynamicsEnsemble, DynamicsEnsembleConfig, GaussianPolicy, GaussianPolicyConfig, QNet,
    QNetConfig, ValueNet, ValueNetConfig,
};
use ndarray::{Array2, ArrayView2, ArrayViewMut2};
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::clip::{actor_step, ActorBatch, Loss, StepStats};
use crate::epochs::gather;

/// Uni-O4 hyperparameters. Step counts are small defaults that fit a 2-core budget; the paper's
/// reference code trains far longer (the task policy's recipe, [`crate::task_policy`], raises
/// them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UniO4Config {
    /// Policy trunk widths (default 3×256, ReLU).
    pub policy_hidden: Vec<usize>,
    /// V and Q trunk widths (default 2×256).
    pub value_hidden: Vec<usize>,
    /// Discount γ (default 0.99).
    pub gamma: f32,
    /// Reward multiplier (default 0.1, online PPO's, so the V handed to PPO is on its scale).
    pub reward_scale: f32,
    /// Polyak rate of the Q target (default 0.005).
    pub tau: f32,
    /// Minibatch of V, Q, BC and dynamics fitting (default 256).
    pub batch: usize,
    /// Gradient steps of V (default 1500).
    pub value_steps: usize,
    /// Gradient steps of Q (default 1500).
    pub q_steps: usize,
    /// Learning rate of V and Q (default 1e-3).
    pub value_lr: f32,
    /// Policy ensemble members (default 4).
    pub members: usize,
    /// BC gradient steps, each training every member (default 1500).
    pub bc_steps: usize,
    /// BC learning rate (default 1e-3).
    pub bc_lr: f32,
    /// BC's learning rate at the last step as a fraction of `bc_lr`, decayed linearly (default
    /// 1: constant).
    pub bc_lr_end_fraction: f32,
    /// Diversity weight α of the ensemble's BC loss (default 0.1).
    pub alpha: f32,
    /// Gradient steps of the OPE dynamics ensemble (default 800).
    pub dyn_steps: usize,
    /// Improvement steps per member (default 300; 0: BC only).
    pub improve_steps: usize,
    /// Improvement minibatch (default 512).
    pub improve_batch: usize,
    /// Initial improvement learning rate, decayed linearly to 0 (default 1e-4).
    pub improve_lr: f32,
    /// Initial PPO clip of the improvement, decayed linearly to 0 (default 0.25).
    pub clip: f32,
    /// Global gradient-norm clip (default 0.5).
    pub max_grad_norm: f32,
    /// OPE every this many improvement steps (default 100).
    pub ope_every: usize,
    /// OPE rollouts, one per start state (default 32).
    pub ope_starts: usize,
    /// OPE rollout length (default 20).
    pub ope_horizon: usize,
    /// Observation dimensions the policy does not read, held at 0 by its normaliser (default
    /// none), e.g. `farl_envs::action_echo_dims`; V, Q and the dynamics still see them.
    pub policy_ignored_obs: Vec<usize>,
}

impl Default for UniO4Config {
    fn default() -> Self {
        Self {
            policy_hidden: vec![256, 256, 256],
            value_hidden: vec![256, 256],
            gamma: 0.99,
            reward_scale: 0.1,
            tau: 0.005,
            batch: 256,
            value_steps: 1500,
            q_steps: 1500,
            value_lr: 1e-3,
            members: 4,
            bc_steps: 1500,
            bc_lr: 1e-3,
            bc_lr_end_fraction: 1.0,
            alpha: 0.1,
            dyn_steps: 800,
            improve_steps: 300,
            improve_batch: 512,
            improve_lr: 1e-4,
            clip: 0.25,
            max_grad_norm: 0.5,
            ope_every: 100,
            ope_starts: 32,
            ope_horizon: 20,
            policy_ignored_obs: Vec::new(),
        }
    }
}

/// `start` at step 0, decayed linearly towards `start · end_fraction` at step `steps`.
fn linear_decay(start: f32, end_fraction: f32, step: usize, steps: usize) -> f32 {
    let progress = step as f32 / steps.max(1) as f32;
    start * (1.0 - progress * (1.0 - end_fraction))
}

/// What the offline phase hands over.
pub struct UniO4Output {
    /// The best member after improvement (by OPE).
    pub policy: GaussianPolicy,
    /// Every member after improvement with its final OPE score, in member order (the best one
    /// included).
    pub members: Vec<(GaussianPolicy, f32)>,
    /// V(s) on the online reward scale (initialises PPO's critic).
    pub value: ValueNet,
    /// The SARSA Q(s, a) of the demos' behaviour, on the same scale (what the improvement climbed).
    pub q: QNet,
    /// Losses, log-likelihoods and OPE scores.
    pub metrics: Metrics,
}

/// The dataset's columns as flat row-major slices, the sources every stage gathers its minibatches
/// from.
struct Batches<'a> {
    data: &'a Dataset,
    od: usize,
    ad: usize,
    obs: &'a [f32],
    next_obs: &'a [f32],
    actions: &'a [f32],
}

impl<'a> Batches<'a> {
    fn new(data: &'a Dataset) -> Result<Self> {
        let flat = |v: ArrayView2<'a, f32>, what: &str| {
            v.to_slice().ok_or_else(|| Error::Config {
                context: "uni-o4".into(),
                message: format!("dataset {what} are not stored row-major"),
            })
        };
        Ok(Self {
            data,
            od: data.obs_dim(),
            ad: data.act_dim(),
            obs: flat(data.obs(), "observations")?,
            next_obs: flat(data.next_obs(), "next observations")?,
            actions: flat(data.actions(), "actions")?,
        })
    }

    /// Transitions.
    fn len(&self) -> usize {
        self.data.len()
    }
}

/// Minibatch buffers, reused from step to step.
#[derive(Default)]
struct Minibatch {
    idx: Vec<usize>,
    next: Vec<usize>,
    obs: Vec<f32>,
    actions: Vec<f32>,
    next_obs: Vec<f32>,
    next_actions: Vec<f32>,
    targets: Vec<f32>,
    weights: Vec<f32>,
}

/// A gathered `(rows, width)` buffer as a view.
fn rows_view(buf: &[f32], width: usize) -> ArrayView2<'_, f32> {
    ArrayView2::from_shape((buf.len() / width.max(1), width), buf).expect("whole rows")
}

/// Batches a fitted loss is reported over: one batch swings 100-fold with whether it holds one of
/// the few failure-terminal rows, whose target drops to the last reward (fragile-push-wall's Q:
/// 0.1–1 on most batches, 20–45 on some, so one batch once read as a bad fit).
const LOSS_WINDOW: usize = 100;

/// Mean of the values recorded over the last `window` of `steps` steps.
struct TailMean {
    from: usize,
    sum: f64,
    count: usize,
}

impl TailMean {
    fn over_last(window: usize, steps: usize) -> Self {
        Self {
            from: steps.saturating_sub(window),
            sum: 0.0,
            count: 0,
        }
    }

    fn record(&mut self, step: usize, value: f32) {
        if step >= self.from {
            self.sum += value as f64;
            self.count += 1;
        }
    }

    fn mean(&self) -> f64 {
        self.sum / self.count.max(1) as f64
    }
}

/// Fills `out` with `k` rows drawn uniformly (with replacement) from `0..n`.
fn sample_idx(rng: &mut FarlRng, n: usize, k: usize, out: &mut Vec<usize>) {
    out.clear();
    out.extend((0..k).map(|_| rng.gen_range(0..n)));
}

/// Discounted Monte-Carlo returns of scaled rewards, per episode.
fn mc_returns(data: &Dataset, gamma: f32, scale: f32) -> Vec<f32> {
    let r = data.rewards();
    let mut g = vec![0.0; data.len()];
    for ep in data.episodes() {
        let mut acc = 0.0;
        for i in ep.range.rev() {
            acc = scale * r[i] + gamma * acc;
            g[i] = acc;
        }
    }
    g
}

/// Mean log π(a|s) over (up to 4096 evenly spaced) transitions: the BC fit.
pub fn mean_log_likelihood(pi: &GaussianPolicy, data: &Dataset) -> Result<f64> {
    let n = data.len();
    let step = (n / 4096).max(1);
    let idx: Vec<usize> = (0..n).step_by(step).collect();
    let b = Batches::new(data)?;
    let (mut o, mut a) = (Vec::new(), Vec::new());
    gather(b.obs, b.od, &idx, &mut o);
    gather(b.actions, b.ad, &idx, &mut a);
    let lp = pi.log_probs(rows_view(&o, b.od), rows_view(&a, b.ad))?;
    Ok(lp.iter().map(|&v| v as f64).sum::<f64>() / lp.len().max(1) as f64)
}

/// Runs the whole offline phase on `data` (one demo kind).
pub fn train(
    data: &Dataset,
    norm: &ObsNormalizer,
    cfg: &UniO4Config,
    seed: u64,
    log: &mut dyn FnMut(&str),
) -> Result<UniO4Output> {
    validate(data, cfg)?;
    let mut st = Offline {
        b: Batches::new(data)?,
        norm,
        cfg,
        seed,
        rng: rng_from_seed(seed),
        mb: Minibatch::default(),
        metrics: Metrics::new(),
        log,
    };
    let value = st.fit_value()?;
    let q = st.fit_q(&value)?;
    let (members, ll_bc) = st.clone_ensemble()?;
    let dynamics = st.fit_dynamics()?;
    let models = Models { value, q, dynamics };
    let starts = ope_start_states(data, cfg.ope_starts, &mut st.rng);
    let handed = st.improve_members(members, &ll_bc, &models, &starts)?;
    st.hand_over(handed, models.value, models.q)
}

/// Refuses data and options the phase cannot run on.
fn validate(data: &Dataset, cfg: &UniO4Config) -> Result<()> {
    cfg.validate("uni-o4")?;
    if data.len() < 2 {
        return Err(Error::Config {
            context: "uni-o4".into(),
            message: format!("needs at least 2 transitions, got {}", data.len()),
        });
    }
    if let Some(&d) = cfg
        .policy_ignored_obs
        .iter()
        .find(|&&d| d >= data.obs_dim())
    {
        return Err(Error::Config {
            context: "uni-o4".into(),
            message: format!(
                "`policy_ignored_obs` names observation dimension {d}, the data has {}",
                data.obs_dim()
            ),
        });
    }
    Ok(())
}

impl UniO4Config {
    /// Refuses values that would run wrong, naming the key and the range (`context` names the
    /// section).
    pub fn validate(&self, context: &str) -> Result<()> {
        use farl_core::validate::{Checker, MAX_COUNT, MAX_HORIZON};
        let c = Checker::new(context);
        c.widths("policy_hidden", &self.policy_hidden)?;
        c.widths("value_hidden", &self.value_hidden)?;
        c.in_half_open("gamma", self.gamma, 0.0, 1.0)?;
        c.positive("reward_scale", self.reward_scale)?;
        c.in_half_open("tau", self.tau, 0.0, 1.0)?;
        for (key, v) in [("batch", self.batch), ("improve_batch", self.improve_batch)] {
            c.count(key, v, 1, 1 << 20)?;
        }
        for (key, v) in [
            ("value_steps", self.value_steps),
            ("q_steps", self.q_steps),
            ("bc_steps", self.bc_steps),
            ("dyn_steps", self.dyn_steps),
            ("improve_steps", self.improve_steps),
        ] {
            c.count(key, v, 0, MAX_COUNT)?;
        }
        c.count("members", self.members, 1, 64)?;
        for (key, v) in [
            ("value_lr", self.value_lr),
            ("bc_lr", self.bc_lr),
            ("improve_lr", self.improve_lr),
            ("max_grad_norm", self.max_grad_norm),
        ] {
            c.positive(key, v)?;
        }
        c.in_range("bc_lr_end_fraction", self.bc_lr_end_fraction, 0.0, 1.0)?;
        c.non_negative("alpha", self.alpha)?;
        c.in_range("clip", self.clip, 0.0, 1.0)?;
        c.count("ope_every", self.ope_every, 1, MAX_COUNT)?;
        c.count("ope_starts", self.ope_starts, 1, 1 << 16)?;
        c.count("ope_horizon", self.ope_horizon, 1, MAX_HORIZON)
    }
}

/// The fitted models the improvement scores against: V and Q for the advantages, the dynamics
/// ensemble and Q for OPE. Each member's improvement takes its own copy (their inference caches
/// are not shared between threads).
#[derive(Clone)]
struct Models {
    value: ValueNet,
    q: QNet,
    dynamics: DynamicsEnsemble,
}

/// Seed offset of member `m`'s improvement stream ([`derive_seed`] of the run's seed).
const IMPROVE_SEED: u64 = 30;

/// One member's OPE-gated improvement: its data, options, models and start states, with a
/// random stream and minibatch buffers of its own, so the members run on any number of threads
/// with the same result.
struct MemberImprovement<'a> {
    b: &'a Batches<'a>,
    cfg: &'a UniO4Config,
    models: Models,
    starts: &'a Array2<f32>,
    rng: FarlRng,
    mb: Minibatch,
}

/// What a member's improvement ends with.
struct Improved {
    /// The last accepted policy.
    policy: GaussianPolicy,
    /// OPE score of the clone and of the last accepted policy.
    ope: (f32, f32),
    /// Updates the OPE gate accepted.
    accepted: usize,
    /// Mean log-likelihood of the data under the last accepted policy.
    loglik: f64,
}

/// What the stages share: the data, the options, the one random stream stages 1–3 draw from in
/// turn (so each stage's draws follow the previous stage's), minibatch buffers, metrics and the
/// log.
struct Offline<'a> {
    b: Batches<'a>,
    norm: &'a ObsNormalizer,
    cfg: &'a UniO4Config,
    seed: u64,
    rng: FarlRng,
    mb: Minibatch,
    metrics: Metrics,
    log: &'a mut dyn FnMut(&str),
}

impl Offline<'_> {
    /// Stage 1a: V(s) ← discounted Monte-Carlo return.
    fn fit_value(&mut self) -> Result<ValueNet> {
        let (cfg, b, mb) = (self.cfg, &self.b, &mut self.mb);
        let returns = mc_returns(b.data, cfg.gamma, cfg.reward_scale);
        let vcfg = ValueNetConfig::new(b.od)
            .hidden(&cfg.value_hidden)
            .normalizer(self.norm.clone());
        let mut value = ValueNet::new(vcfg, derive_seed(self.seed, 1))?;
        let mut adam = Adam::new(AdamConfig::default().lr(cfg.value_lr));
        let dev = value.dev().clone();
        let mut vloss = TailMean::over_last(LOSS_WINDOW, cfg.value_steps);
        for step in 0..cfg.value_steps {
            sample_idx(&mut self.rng, b.len(), cfg.batch, &mut mb.idx);
            gather(b.obs, b.od, &mb.idx, &mut mb.obs);
            mb.targets.clear();
            mb.targets.extend(mb.idx.iter().map(|&i| returns[i]));
            let y = dev.tensor_from_vec(mb.targets.clone(), (mb.idx.len(), 1));
            let v = value.forward(trace(value.obs_tensor(rows_view(&mb.obs, b.od))?));
            let loss = (v - y).square().mean();
            vloss.record(step, loss.array());
            let mut g = loss.backward();
            adam.step(value.store_mut(), &mut g);
        }
        let vloss = vloss.mean();
        self.metrics.insert("value/mse", vloss);
        (self.log)(&format!(
            "V fitted: mse {vloss:.4} (mean of the last {LOSS_WINDOW} batches)"
        ));
        Ok(value)
    }

    /// Stage 1b: Q(s, a) ← r + γ·Q'(s', a') (SARSA, twin, Polyak target).
    fn fit_q(&mut self, value: &ValueNet) -> Result<QNet> {
        let (cfg, b, mb) = (self.cfg, &self.b, &mut self.mb);
        let data = b.data;
        let (next_idx, bootstrap_v) = sarsa_links(data, value)?;
        let qcfg = QNetConfig::new(b.od, b.ad)
            .hidden(&cfg.value_hidden)
            .normalizer(self.norm.clone());
        let mut q = QNet::new(qcfg.clone(), derive_seed(self.seed, 2))?;
        let mut q_target = QNet::new(qcfg, derive_seed(self.seed, 2))?;
        q_target.store_mut().copy_from_store(q.store())?;
        let qids: Vec<_> = q.store().ids().collect();
        let mut adam = Adam::new(AdamConfig::default().lr(cfg.value_lr));
        let dev = q.dev().clone();
        let rewards = data.rewards();
        let mut qloss = TailMean::over_last(LOSS_WINDOW, cfg.q_steps);
        for step in 0..cfg.q_steps {
            sample_idx(&mut self.rng, b.len(), cfg.batch, &mut mb.idx);
            gather(b.obs, b.od, &mb.idx, &mut mb.obs);
            gather(b.actions, b.ad, &mb.idx, &mut mb.actions);
            mb.next.clear();
            mb.next
                .extend(mb.idx.iter().map(|&i| next_idx[i].unwrap_or(i)));
            gather(b.obs, b.od, &mb.next, &mut mb.next_obs);
            gather(b.actions, b.ad, &mb.next, &mut mb.next_actions);
            let (o2, a2) = (
                rows_view(&mb.next_obs, b.od),
                rows_view(&mb.next_actions, b.ad),
            );
            let q_next = q_target.predict_min(o2, a2)?;
            mb.targets.clear();
            mb.targets
                .extend(mb.idx.iter().zip(&q_next).map(|(&i, &qn)| {
                    let next = (next_idx[i], qn, bootstrap_v[i]);
                    sarsa_target(cfg, rewards[i], data.terminated()[i], next)
                }));
            let yt = dev.tensor_from_vec(mb.targets.clone(), (mb.idx.len(), 1));
            let (o, a) = (rows_view(&mb.obs, b.od), rows_view(&mb.actions, b.ad));
            let outs = q.forward_all(trace(q.input_tensor(o, a)?));
            let mut loss: Option<Tensor<(), f32, Cpu, _>> = None;
            for out in outs {
                let l = (out - yt.clone()).square().mean();
                loss = Some(match loss {
                    None => l,
                    Some(acc) => acc + l,
                });
            }
            let Some(loss) = loss else {
                return Err(Error::Config {
                    context: "uni-o4".into(),
                    message: "the Q ensemble has no members".into(),
                });
            };
            qloss.record(step, loss.array());
            let mut g = loss.backward();
            adam.step(q.store_mut(), &mut g);
            polyak_update(q_target.store_mut(), &qids, q.store(), &qids, cfg.tau);
        }
        let qloss = qloss.mean();
        self.metrics.insert("q/mse", qloss);
        (self.log)(&format!(
            "Q fitted (SARSA): TD mse {qloss:.4} (sum over the twins, mean of the last {LOSS_WINDOW} batches)"
        ));
        Ok(q)
    }

    /// Stage 2: the ensemble behaviour-cloned with the diversity term. Returns the members and their
    /// mean log-likelihoods of the data.
    fn clone_ensemble(&mut self) -> Result<(Vec<GaussianPolicy>, Vec<f64>)> {
        let (cfg, b) = (self.cfg, &self.b);
        let members = cfg.members.max(1);
        let policy_norm = self.norm.clone().ignoring(&cfg.policy_ignored_obs);
        let mut pis: Vec<GaussianPolicy> = (0..members)
            .map(|m| {
                GaussianPolicy::try_new(
                    GaussianPolicyConfig::new(b.od, b.ad)
                        .hidden(&cfg.policy_hidden)
                        .normalizer(policy_norm.clone()),
                    derive_seed(self.seed, 10 + m as u64),
                )
            })
            .collect::<std::result::Result<_, _>>()?;
        let before = mean_log_likelihood(&pis[0], b.data)?;
        self.metrics.insert("bc/loglik_before", before);
        let mut adams: Vec<Adam> = (0..members)
            .map(|_| Adam::new(AdamConfig::default().lr(cfg.bc_lr)))
            .collect();
        let mut bc_loss = 0.0;
        for step in 0..cfg.bc_steps {
            let lr = linear_decay(cfg.bc_lr, cfg.bc_lr_end_fraction, step, cfg.bc_steps);
            for adam in &mut adams {
                adam.cfg.lr = lr;
            }
            sample_idx(&mut self.rng, b.len(), cfg.batch, &mut self.mb.idx);
            bc_loss = bc_step(&mut pis, &mut adams, b, &mut self.mb, cfg.alpha)?;
        }
        let ll_bc: Vec<f64> = pis
            .iter()
            .map(|p| mean_log_likelihood(p, b.data))
            .collect::<Result<_>>()?;
        let after = ll_bc.iter().sum::<f64>() / ll_bc.len() as f64;
        self.metrics.insert("bc/loss", bc_loss as f64);
        self.metrics.insert("bc/loglik_after", after);
        (self.log)(&format!(
            "BC ensemble of {members}: log-likelihood {before:.2} -> {after:.2}"
        ));
        Ok((pis, ll_bc))
    }

    /// Stage 3: the dynamics ensemble for OPE (trained only when there is an improvement to gate).
    fn fit_dynamics(&mut self) -> Result<DynamicsEnsemble> {
        let (cfg, b, mb) = (self.cfg, &self.b, &mut self.mb);
        let mut dyn_cfg = DynamicsEnsembleConfig::new(b.od, b.ad);
        dyn_cfg.members = 3;
        dyn_cfg.hidden = vec![200, 200];
        dyn_cfg.normalizer = Some(self.norm.clone());
        let mut dynamics = DynamicsEnsemble::new(dyn_cfg, derive_seed(self.seed, 3))?;
        if cfg.improve_steps == 0 {
            return Ok(dynamics);
        }
        let rewards = b.data.rewards();
        let mut dyn_loss = 0.0;
        for _ in 0..cfg.dyn_steps {
            sample_idx(&mut self.rng, b.len(), cfg.batch, &mut mb.idx);
            gather(b.obs, b.od, &mb.idx, &mut mb.obs);
            gather(b.actions, b.ad, &mb.idx, &mut mb.actions);
            gather(b.next_obs, b.od, &mb.idx, &mut mb.next_obs);
            mb.targets.clear();
            mb.targets
                .extend(mb.idx.iter().map(|&i| rewards[i] * cfg.reward_scale));
            dyn_loss = dynamics.train_step(
                rows_view(&mb.obs, b.od),
                rows_view(&mb.actions, b.ad),
                rows_view(&mb.next_obs, b.od),
                ndarray::ArrayView1::from(&mb.targets),
            )?;
        }
        self.metrics.insert("dynamics/mse", dyn_loss as f64);
        (self.log)(&format!("dynamics ensemble fitted: mse {dyn_loss:.4}"));
        Ok(dynamics)
    }

    /// Stage 4 for every member at once, on the cores; returns each member's last accepted
    /// policy and its OPE score, in member order.
    fn improve_members(
        &mut self,
        members: Vec<GaussianPolicy>,
        ll_bc: &[f64],
        models: &Models,
        starts: &Array2<f32>,
    ) -> Result<Vec<(GaussianPolicy, f32)>> {
        let runs: Vec<_> = members
            .into_iter()
            .enumerate()
            .map(|(m, pi_bc)| {
                let run = MemberImprovement {
                    b: &self.b,
                    cfg: self.cfg,
                    models: models.clone(),
                    starts,
                    rng: rng_from_seed(derive_seed(self.seed, IMPROVE_SEED + m as u64)),
                    mb: Minibatch::default(),
                };
                (run, pi_bc)
            })
            .collect();
        let improved: Vec<Result<Improved>> = runs
            .into_par_iter()
            .map(|(run, pi_bc)| run.run(pi_bc))
            .collect();
        let mut handed = Vec::with_capacity(improved.len());
        for (m, r) in improved.into_iter().enumerate() {
            let r = r?;
            let ((base, best), accepted, ll) = (r.ope, r.accepted, r.loglik);
            self.metrics
                .insert(format!("ope/member{m}_bc"), base as f64);
            self.metrics
                .insert(format!("ope/member{m}_final"), best as f64);
            self.metrics
                .insert(format!("ope/member{m}_accepted"), accepted as f64);
            self.metrics.insert(format!("ope/member{m}_loglik"), ll);
            (self.log)(&format!(
                "member {m}: OPE {base:.3} -> {best:.3} ({accepted} accepted updates), log-likelihood {:.2} -> {ll:.2}",
                ll_bc[m]
            ));
            handed.push((r.policy, best));
        }
        Ok(handed)
    }

    /// Stage 5: hands over the member with the best OPE score, and every member with its score.
    fn hand_over(
        mut self,
        handed: Vec<(GaussianPolicy, f32)>,
        value: ValueNet,
        q: QNet,
    ) -> Result<UniO4Output> {
        let (mut best, mut best_score) = (0, f32::NEG_INFINITY);
        for (m, &(_, score)) in handed.iter().enumerate() {
            if score > best_score {
                (best, best_score) = (m, score);
            }
        }
        let policy = handed[best].0.clone();
        self.metrics.insert("handover/member", best as f64);
        self.metrics.insert("handover/ope", best_score as f64);
        let ll = mean_log_likelihood(&policy, self.b.data)?;
        self.metrics.insert("policy/loglik", ll);
        Ok(UniO4Output {
            policy,
            members: handed,
            value,
            q,
            metrics: self.metrics,
        })
    }
}

impl MemberImprovement<'_> {
    /// Stage 4: PPO-clip steps from the clone `pi_bc`, each kept only when OPE scores it above
    /// the best so far.
    fn run(mut self, pi_bc: GaussianPolicy) -> Result<Improved> {
        let cfg = self.cfg;
        let horizon = cfg.ope_horizon;
        let score = |pi: &GaussianPolicy, m: &Models| {
            ope_score(pi, &m.dynamics, &m.q, self.starts, horizon)
        };
        let base = score(&pi_bc, &self.models)?;
        let (mut best, mut accepted) = (base, 0);
        let mut pi_old = pi_bc.clone();
        let mut pi = pi_bc;
        let mut adam = Adam::new(
            AdamConfig::default()
                .lr(cfg.improve_lr)
                .clip(cfg.max_grad_norm),
        );
        for k in 0..cfg.improve_steps {
            adam.cfg.lr = linear_decay(cfg.improve_lr, 0.0, k, cfg.improve_steps);
            let clip = linear_decay(cfg.clip, 0.0, k, cfg.improve_steps);
            self.step(&mut pi, &pi_old, &mut adam, clip)?;
            if (k + 1) % cfg.ope_every.max(1) == 0 || k + 1 == cfg.improve_steps {
                let s = score(&pi, &self.models)?;
                if s > best {
                    best = s;
                    pi_old = pi.clone();
                    accepted += 1;
                }
            }
        }
        // How far the improvement moved the member from the demos' actions: the OPE gate scores
        // with the same Q that the update climbs, so it cannot see Q being exploited off the data.
        let loglik = mean_log_likelihood(&pi_old, self.b.data)?;
        Ok(Improved {
            policy: pi_old,
            ope: (base, best),
            accepted,
            loglik,
        })
    }

    /// One improvement step: actions sampled from π_old on a fresh minibatch of states, A =
    /// Q(s, a) − V(s) normalised, one PPO-clip step of π ([`crate::clip::actor_step`]).
    fn step(
        &mut self,
        pi: &mut GaussianPolicy,
        pi_old: &GaussianPolicy,
        adam: &mut Adam,
        clip: f32,
    ) -> Result<StepStats> {
        let (b, mb, models) = (self.b, &mut self.mb, &self.models);
        sample_idx(&mut self.rng, b.len(), self.cfg.improve_batch, &mut mb.idx);
        gather(b.obs, b.od, &mb.idx, &mut mb.obs);
        let rows = mb.idx.len();
        mb.actions.clear();
        mb.actions.resize(rows * b.ad, 0.0);
        let o = rows_view(&mb.obs, b.od);
        let a = ArrayViewMut2::from_shape((rows, b.ad), &mut mb.actions[..]).expect("rows");
        let old_lp = pi_old.sample_with_log_probs(o, &mut self.rng, a)?;
        let a = rows_view(&mb.actions, b.ad);
        let qv = models.q.predict_min(o, a)?;
        let vv = models.value.predict(o)?;
        mb.targets.clear();
        mb.targets.extend(qv.iter().zip(&vv).map(|(q, v)| q - v));
        crate::gae::normalize_advantages(&mut mb.targets);
        // Every sampled row counts.
        mb.weights.clear();
        mb.weights.resize(rows, 1.0);
        let batch = ActorBatch {
            rows: &mb.idx,
            obs: o,
            actions: &mb.actions,
            old_log_probs: &old_lp,
            advantages: &mb.targets,
            weights: &mb.weights,
        };
        actor_step(pi, adam, &batch, clip, 0.0, None)
    }
}

/// The SARSA target of a transition with reward `reward`: the scaled reward alone where the
/// episode terminated, plus γ·Q'(s', a') where the episode goes on, γ·V(s') at a truncated end.
/// `next` holds the index of the next transition, Q' there and V(s').
fn sarsa_target(
    cfg: &UniO4Config,
    reward: f32,
    terminated: bool,
    next: (Option<usize>, f32, f32),
) -> f32 {
    let r = cfg.reward_scale * reward;
    match (next.0, terminated) {
        (_, true) => r,
        (Some(_), false) => r + cfg.gamma * next.1,
        (None, false) => r + cfg.gamma * next.2,
    }
}

/// A member's BC loss with the diversity term over a minibatch, the Uni-O4 reference's
/// −(1 + α)·E[log π_i(a|s)] + α·E[max_j log π_j(a|s)], in its two parts: the term that is
/// differentiated, from `lp` = log π_i per row (on the tape), and the max term, a constant (the
/// max is not differentiated, so every row of every member carries the weight 1 + α).
fn diversity_bc_loss(lp: Mat<Tp>, alpha: f32) -> Loss {
    lp.mean() * -(1.0 + alpha)
}

/// The constant part of [`diversity_bc_loss`]: α·E[max_j log π_j(a|s)], `max_lp` the maximum
/// over the members per row.
fn diversity_max_term(max_lp: &[f32], alpha: f32) -> f32 {
    alpha * max_lp.iter().sum::<f32>() / max_lp.len().max(1) as f32
}

/// One BC step of member `p` on the gathered minibatch; returns its differentiated loss and its
/// log-probabilities per row (at its parameters before the step).
fn bc_member_step(
    p: &mut GaussianPolicy,
    adam: &mut Adam,
    obs: ArrayView2<'_, f32>,
    actions: ArrayView2<'_, f32>,
    alpha: f32,
) -> Result<(f32, Vec<f32>)> {
    let x = p.obs_tensor(obs)?;
    let at = farl_models::nn::mat_from_view(p.dev(), actions);
    let lp = p.dist(trace(x)).log_prob(&at);
    let lp_rows = lp.as_vec();
    let loss = diversity_bc_loss(lp, alpha);
    let value = loss.array();
    let mut g = loss.backward();
    adam.step(p.store_mut(), &mut g);
    Ok((value, lp_rows))
}

/// One BC step of every member (on the cores) on the minibatch rows `mb.idx`, each on its
/// [`diversity_bc_loss`] with weight `alpha`. Returns the loss averaged over the members.
fn bc_step(
    pis: &mut [GaussianPolicy],
    adams: &mut [Adam],
    b: &Batches<'_>,
    mb: &mut Minibatch,
    alpha: f32,
) -> Result<f32> {
    let members = pis.len();
    gather(b.obs, b.od, &mb.idx, &mut mb.obs);
    gather(b.actions, b.ad, &mb.idx, &mut mb.actions);
    let rows = mb.idx.len();
    let (obs, actions) = (rows_view(&mb.obs, b.od), rows_view(&mb.actions, b.ad));
    let stepped: Vec<Result<(f32, Vec<f32>)>> = pis
        .par_iter_mut()
        .zip(adams.par_iter_mut())
        .map(|(p, adam)| bc_member_step(p, adam, obs, actions, alpha))
        .collect();
    let stepped: Vec<(f32, Vec<f32>)> = stepped.into_iter().collect::<Result<_>>()?;
    // max_j log π_j(a|s) per row, at the members' parameters before this step.
    let max_lp: Vec<f32> = (0..rows)
        .map(|r| {
            stepped
                .iter()
                .map(|(_, lp)| lp[r])
                .fold(f32::NEG_INFINITY, f32::max)
        })
        .collect();
    let max_term = diversity_max_term(&max_lp, alpha);
    let bc_loss = stepped
        .iter()
        .map(|(loss, _)| (loss + max_term) / members as f32)
        .sum();
    Ok(bc_loss)
}

/// For each transition: the index of the next transition of its episode (the SARSA a'), and V(s')
/// for episode ends that are not terminal (truncated demos bootstrap from V).
fn sarsa_links(data: &Dataset, value: &ValueNet) -> Result<(Vec<Option<usize>>, Vec<f32>)> {
    let mut next = vec![None; data.len()];
    for ep in data.episodes() {
        let last = ep.range.end.saturating_sub(1);
        for (i, n) in next.iter_mut().enumerate().take(last).skip(ep.range.start) {
            *n = Some(i + 1);
        }
    }
    let v_next = value.predict(data.next_obs())?;
    Ok((next, v_next))
}

/// Episode start states first, then random dataset states, up to `k`.
fn ope_start_states(data: &Dataset, k: usize, rng: &mut FarlRng) -> Array2<f32> {
    let mut rows: Vec<usize> = data.episodes().iter().map(|e| e.range.start).collect();
    rows.truncate(k);
    while rows.len() < k {
        rows.push(rng.gen_range(0..data.len()));
    }
    let obs = data.obs();
    let mut out = Array2::zeros((rows.len(), data.obs_dim()));
    for (r, &i) in rows.iter().enumerate() {
        out.row_mut(r).assign(&obs.row(i));
    }
    out
}

/// OPE score: mean Q(s_t, π(s_t)) along model rollouts of the mean policy, members taken in turn.
fn ope_score(
    pi: &GaussianPolicy,
    dynamics: &DynamicsEnsemble,
    q: &QNet,
    starts: &Array2<f32>,
    horizon: usize,
) -> Result<f32> {
    let (rows, od) = starts.dim();
    let mut s = starts.clone();
    let mut a = Array2::zeros((rows, pi.act_dim()));
    let mut total = 0.0f64;
    let mut count = 0usize;
    let mut rng = rng_from_seed(0);
    for t in 0..horizon.max(1) {
        pi.act_batch(s.view(), ActMode::Mean, &mut rng, a.view_mut())?;
        let qv = q.predict_min(s.view(), a.view())?;
        total += qv.iter().map(|&v| v as f64).sum::<f64>();
        count += qv.len();
        let (next, _) = dynamics.predict(t % dynamics.num_members(), s.view(), a.view())?;
        s = Array2::from_shape_vec((rows, od), next).expect("dynamics rows");
        // Model rollouts can diverge far from the data; keep them finite.
        s.mapv_inplace(|v| {
            if v.is_finite() {
                v.clamp(-10.0, 10.0)
            } else {
                0.0
            }
        });
    }
    Ok((total / count.max(1) as f64) as f32)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::toy::Reach;
    use farl_core::{DemoKind, Env, TransitionRef};
    use rand_distr::{Distribution, Normal};

    /// Demos of a noisy proportional controller on the toy reach task.
    pub(crate) fn reach_demos(episodes: u32, seed: u64) -> Dataset {
        let mut env = Reach::new();
        let mut d = Dataset::new("toy-reach", 2, 1);
        let mut rng = rng_from_seed(seed);
        let noise = Normal::new(0.0f32, 0.2).unwrap();
        let (mut o, mut o2) = ([0.0f32; 2], [0.0f32; 2]);
        for e in 0..episodes {
            env.reset(derive_seed(seed, e as u64), &mut o).unwrap();
            loop {
                let a = [(5.0 * (o[1] - o[0])).clamp(-1.0, 1.0) + noise.sample(&mut rng)];
                let r = env.step(&a, &mut o2).unwrap();
                d.push(TransitionRef {
                    obs: &o,
                    action: &a,
                    reward: r.reward,
                    cost: r.cost,
                    next_obs: &o2,
                    terminated: r.terminated,
                    truncated: r.truncated,
                    episode: e,
                    kind: DemoKind::Task,
                })
                .unwrap();
                o = o2;
                if r.done() {
                    break;
                }
            }
        }
        d
    }

    #[test]
    fn bc_drives_log_likelihood_up_and_handover_keeps_it() {
        let data = reach_demos(20, 1);
        let cfg = UniO4Config {
            policy_hidden: vec![32, 32],
            value_hidden: vec![32, 32],
            members: 2,
            value_steps: 50,
            q_steps: 50,
            bc_steps: 300,
            dyn_steps: 30,
            improve_steps: 20,
            improve_batch: 64,
            batch: 64,
            ope_every: 10,
            ope_starts: 8,
            ope_horizon: 5,
            ..UniO4Config::default()
        };
        let out = train(&data, &data.obs_normalizer(), &cfg, 3, &mut |_| {}).unwrap();
        let before = out.metrics.get("bc/loglik_before").unwrap();
        let after = out.metrics.get("bc/loglik_after").unwrap();
        // Demo noise σ = 0.2 bounds the attainable mean log-likelihood at
        // −ln 0.2 − ½ln 2π − ½ ≈ 0.19; the untrained policy (σ = e^−0.5) scores ≈ −0.7.
        assert!(
            after > before + 0.5 && after > 0.0,
            "log-likelihood {before:.3} -> {after:.3}"
        );
        assert!(out.metrics.get("policy/loglik").unwrap() > 0.0);
        assert!(out.metrics.get("ope/member0_final").unwrap().is_finite());
        // The handed-over V predicts the scaled returns' sign and size roughly (rewards ≤ 1).
        let v = out.value.predict(data.obs()).unwrap();
        assert!(v.iter().all(|x| x.is_finite() && x.abs() < 5.0));
    }

    #[test]
    fn members_on_a_pool_of_threads_train_as_on_one_thread() {
        let data = reach_demos(10, 2);
        let cfg = UniO4Config {
            policy_hidden: vec![16],
            value_hidden: vec![16],
            members: 3,
            value_steps: 10,
            q_steps: 10,
            bc_steps: 30,
            dyn_steps: 10,
            improve_steps: 10,
            improve_batch: 32,
            batch: 32,
            ope_every: 5,
            ope_starts: 4,
            ope_horizon: 3,
            ..UniO4Config::default()
        };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let out = pool
                .install(|| train(&data, &data.obs_normalizer(), &cfg, 5, &mut |_| {}))
                .unwrap();
            let members: Vec<(Vec<f32>, f32)> = out
                .members
                .iter()
                .map(|(m, score)| (m.store().flat(), *score))
                .collect();
            (
                members,
                out.policy.store().flat(),
                format!("{:?}", out.metrics),
            )
        };
        let one = run(1);
        assert_ne!(one.0[0].0, one.0[1].0, "the members differ");
        assert_eq!(one, run(3));
    }

    #[test]
    fn bc_weighs_every_row_of_every_member_by_one_plus_alpha_and_reports_the_max_term() {
        // A member's log-probabilities on two rows: on row 0 it is the most likely member (its
        // log-prob is the max), on row 1 another member is.
        let mut store = farl_models::nn::ParamStore::new();
        let id = store.add("log_prob", 2, 1, vec![-0.5, -2.0]);
        let max_lp = [-0.5f32, -1.0];
        let alpha = 0.1;
        let loss = diversity_bc_loss(store.traced(id), alpha);
        let value = loss.array() + diversity_max_term(&max_lp, alpha);
        let mut g = loss.backward();
        let grad = store.grad(&mut g, id).to_vec();
        // The same weight 1 + α on both rows, the one where the member is the most likely too.
        for gr in &grad {
            assert!((gr + (1.0 + alpha) / 2.0).abs() < 1e-6, "gradient {grad:?}");
        }
        // −(1 + α)·mean(log π_i) + α·mean(max_j log π_j).
        let expect = -(1.0 + alpha) * (-1.25) + alpha * (-0.75);
        assert!((value - expect).abs() < 1e-6, "loss {value}");
    }

    #[test]
    fn a_fitted_loss_is_the_mean_of_the_last_window_of_batches() {
        let mut tail = TailMean::over_last(2, 5);
        for (step, v) in [1.0, 2.0, 3.0, 40.0, 6.0].into_iter().enumerate() {
            tail.record(step, v);
        }
        assert_eq!(tail.mean(), 23.0);
        // Fewer steps than the window: every step counts.
        let mut short = TailMean::over_last(100, 3);
        for step in 0..3 {
            short.record(step, step as f32);
        }
        assert_eq!(short.mean(), 1.0);
    }

    #[test]
    fn linear_decay_runs_from_the_start_value_to_its_end_fraction() {
        assert_eq!(linear_decay(1e-3, 0.0, 0, 100), 1e-3);
        assert!((linear_decay(1e-3, 0.0, 50, 100) - 5e-4).abs() < 1e-9);
        assert!((linear_decay(1e-3, 0.2, 100, 100) - 2e-4).abs() < 1e-9);
        // An end fraction of 1 is a constant rate; zero steps do not divide by zero.
        assert_eq!(linear_decay(0.3, 1.0, 70, 100), 0.3);
        assert_eq!(linear_decay(0.3, 0.0, 0, 0), 0.3);
    }

    #[test]
    fn ignored_observation_dims_do_not_move_the_policy() {
        let data = reach_demos(10, 2);
        let cfg = UniO4Config {
            policy_hidden: vec![16],
            value_hidden: vec![16],
            members: 1,
            value_steps: 5,
            q_steps: 5,
            bc_steps: 100,
            dyn_steps: 5,
            improve_steps: 0,
            batch: 32,
            policy_ignored_obs: vec![1],
            ..UniO4Config::default()
        };
        let out = train(&data, &data.obs_normalizer(), &cfg, 4, &mut |_| {}).unwrap();
        let act = |o: [f32; 2]| {
            let mut a = [0.0f32];
            let mut rng = rng_from_seed(0);
            Policy::act(&out.policy, &o, ActMode::Mean, &mut rng, &mut a).unwrap();
            a[0]
        };
        // The policy still reads dimension 0 (the demos' action depends on o[1] - o[0])...
        assert!((act([0.5, 0.0]) - act([-0.5, 0.0])).abs() > 1e-3);
        // ...and not dimension 1.
        assert!((act([0.2, -0.7]) - act([0.2, 0.9])).abs() < 1e-6);
    }
}
