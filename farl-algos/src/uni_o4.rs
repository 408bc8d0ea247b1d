//! Uni-O4's offline phase (DESIGN §5.1), used for both the task policy (task demos) and the
//! recovery policy (recovery demos). Top to bottom:
//! 1. V(s) fitted to discounted Monte-Carlo returns; Q(s, a) (twin) by SARSA targets
//!    r + γ·Q'(s', a') with a Polyak target;
//! 2. an ensemble of Gaussian policies behaviour-cloned with the diversity term
//!    −log π_i(a|s) − α·(log π_i(a|s) − max_j log π_j(a|s)) (max over members, not differentiated);
//! 3. a dynamics ensemble for off-policy evaluation (OPE);
//! 4. per member, PPO-clip improvement on actions sampled from π_old with A = Q(s,a) − V(s)
//!    normalised, clip and lr decayed to 0; every `ope_every` updates the candidate is scored by
//!    OPE (rollouts in the dynamics ensemble from dataset states, score = mean Q(s, π(s))) and
//!    π_old advances only if the score improved;
//! 5. hand-over of the member with the best OPE score. Every member comes back too, with its
//!    score, so a caller with an env can pick by a short real evaluation instead (DESIGN §5.1
//!    breaks ties that way; `farl pretrain` compares every member, since OPE does not rank them).
//!
//! Rewards are scaled by `reward_scale` (0.1, as online PPO) so the V handed to PPO is on its scale.

use dfdx::prelude::*;
use farl_core::rng::{derive_seed, rng_from_seed, FarlRng};
use farl_core::{ActMode, Dataset, Error, Metrics, ObsNormalizer, Policy, Result};
use farl_models::nn::{polyak_update, trace, Adam, AdamConfig};
use farl_models::{
    DynamicsEnsemble, DynamicsEnsembleConfig, GaussianPolicy, GaussianPolicyConfig, QNet,
    QNetConfig, ValueNet, ValueNetConfig,
};
use ndarray::Array2;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Uni-O4 hyperparameters. Step counts are small defaults that fit the 2-core budget; the paper's
/// reference code trains far longer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UniO4Config {
    /// Policy trunk widths (DESIGN: 3×256 ReLU).
    pub policy_hidden: Vec<usize>,
    /// V and Q widths.
    pub value_hidden: Vec<usize>,
    /// Discount γ.
    pub gamma: f32,
    /// Reward multiplier (matches online PPO's reward scale).
    pub reward_scale: f32,
    /// Polyak rate of the Q target.
    pub tau: f32,
    /// Minibatch of V, Q, BC and dynamics fitting.
    pub batch: usize,
    /// Gradient steps of V.
    pub value_steps: usize,
    /// Gradient steps of Q.
    pub q_steps: usize,
    /// Learning rate of V and Q.
    pub value_lr: f32,
    /// Ensemble members.
    pub members: usize,
    /// BC gradient steps (each trains every member).
    pub bc_steps: usize,
    /// BC learning rate.
    pub bc_lr: f32,
    /// BC's learning rate at the last step, as a fraction of `bc_lr` (decayed linearly; 1 =
    /// constant). Decaying to 0 did not make fragile-push-wall's members better or less spread
    /// (4 × 4000 steps, 30 episodes each: 44 / 65 / 43 / 45 decayed, 52 / 57 / 45 / 40 constant).
    pub bc_lr_end_fraction: f32,
    /// How much more often BC samples the demo rows where the demonstrator's intended action
    /// switches (`switch_scores`) than the others (1 = uniform). Keyframe-focused imitation
    /// (Wen et al. 2021): a clone of a noisy switching expert otherwise averages the few rows
    /// just past a switch into the many before it and keeps doing the old thing. Off by default:
    /// on fragile-push-wall (5×, window 8, fraction 0.18, the `farl pretrain` recipe, 100
    /// episodes per member) it cut the wall hits (data seed 2: 1–9 failure episodes against
    /// 22–32) but the members stood still more, 41–57 vs demos 63.2 and 45–58 vs 70.7 on seed 1.
    pub bc_switch_weight: f32,
    /// Steps on each side of a row that `switch_scores` averages the actions over.
    pub bc_switch_window: usize,
    /// Fraction of the rows, those with the highest switch score, that `bc_switch_weight` boosts.
    pub bc_switch_fraction: f32,
    /// Diversity weight α.
    pub alpha: f32,
    /// Dynamics-ensemble gradient steps.
    pub dyn_steps: usize,
    /// Improvement steps per member (0 = BC only).
    pub improve_steps: usize,
    /// Improvement minibatch.
    pub improve_batch: usize,
    /// Initial improvement learning rate (decayed linearly to 0).
    pub improve_lr: f32,
    /// Initial PPO clip (decayed linearly to 0).
    pub clip: f32,
    /// Gradient-norm clip.
    pub max_grad_norm: f32,
    /// OPE every this many improvement steps.
    pub ope_every: usize,
    /// OPE rollouts (start states).
    pub ope_starts: usize,
    /// OPE rollout length.
    pub ope_horizon: usize,
    /// Observation dimensions the policy does not read (held at 0 by its normaliser), e.g.
    /// `farl_envs::action_echo_dims`; V, Q and the dynamics still see the whole observation.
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
            bc_switch_weight: 1.0,
            bc_switch_window: 8,
            bc_switch_fraction: 0.18,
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

/// Column views of a dataset used by every stage.
struct Batches<'a> {
    data: &'a Dataset,
    od: usize,
    ad: usize,
}

impl Batches<'_> {
    fn gather(&self, idx: &[usize], next: bool) -> (Array2<f32>, Array2<f32>) {
        let src = if next {
            self.data.next_obs()
        } else {
            self.data.obs()
        };
        let acts = self.data.actions();
        let mut o = Array2::zeros((idx.len(), self.od));
        let mut a = Array2::zeros((idx.len(), self.ad));
        for (r, &i) in idx.iter().enumerate() {
            o.row_mut(r).assign(&src.row(i));
            a.row_mut(r).assign(&acts.row(i));
        }
        (o, a)
    }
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

fn sample_idx(rng: &mut FarlRng, n: usize, k: usize) -> Vec<usize> {
    (0..k).map(|_| rng.gen_range(0..n)).collect()
}

/// Per demo row, how sharply the demonstrator's intended action changes there: the norm of the
/// action's mean over the next `window` steps of its episode minus its mean over the previous
/// `window` (fewer at the episode's ends; 0 at its first step). White action noise largely
/// averages out of both means, a switch of the demonstrator's plan does not.
pub fn switch_scores(data: &Dataset, window: usize) -> Vec<f32> {
    let acts = data.actions();
    let ad = data.act_dim();
    let window = window.max(1);
    let mut out = vec![0.0; data.len()];
    let mut fwd = vec![0.0f64; ad];
    let mut bwd = vec![0.0f64; ad];
    for ep in data.episodes() {
        let r = ep.range.clone();
        for t in r.clone() {
            let fwd_rows = t..(t + window).min(r.end);
            let bwd_rows = t.saturating_sub(window).max(r.start)..t;
            if bwd_rows.is_empty() {
                continue;
            }
            let mean_into = |rows: std::ops::Range<usize>, m: &mut [f64]| {
                m.fill(0.0);
                let k = rows.len() as f64;
                for u in rows {
                    for (d, v) in m.iter_mut().enumerate() {
                        *v += acts[[u, d]] as f64 / k;
                    }
                }
            };
            mean_into(fwd_rows, &mut fwd);
            mean_into(bwd_rows, &mut bwd);
            let d2: f64 = fwd.iter().zip(&bwd).map(|(f, b)| (f - b).powi(2)).sum();
            out[t] = d2.sqrt() as f32;
        }
    }
    out
}

/// Minibatch rows drawn with probability proportional to a row weight, or uniformly.
enum RowSampler {
    Uniform(usize),
    /// Running sums of the row weights.
    Weighted(Vec<f64>),
}

/// Per demo row, its BC sampling weight: `weight` for the `fraction` of rows with the highest
/// `switch_scores` over `window` (ties included), 1 for the rest.
pub fn switch_weights(data: &Dataset, weight: f32, window: usize, fraction: f32) -> Vec<f32> {
    let n = data.len();
    let scores = switch_scores(data, window);
    let mut sorted = scores.clone();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let k = ((fraction.clamp(0.0, 1.0) * n as f32).round() as usize).clamp(1, n.max(1));
    let Some(&threshold) = sorted.get(k - 1) else {
        return Vec::new();
    };
    scores
        .iter()
        .map(|&s| if s >= threshold { weight } else { 1.0 })
        .collect()
}

impl RowSampler {
    /// BC's sampler: rows weighted by `switch_weights` (uniform when `weight` is 1 or `fraction`
    /// is 0, drawing the same rows as before the option existed).
    fn for_switches(data: &Dataset, weight: f32, window: usize, fraction: f32) -> Self {
        if weight == 1.0 || fraction <= 0.0 {
            return RowSampler::Uniform(data.len());
        }
        let mut acc = 0.0f64;
        RowSampler::Weighted(
            switch_weights(data, weight, window, fraction)
                .into_iter()
                .map(|w| {
                    acc += w as f64;
                    acc
                })
                .collect(),
        )
    }

    fn sample(&self, rng: &mut FarlRng, k: usize) -> Vec<usize> {
        match self {
            RowSampler::Uniform(n) => sample_idx(rng, *n, k),
            RowSampler::Weighted(cum) => {
                let total = cum[cum.len() - 1];
                (0..k)
                    .map(|_| {
                        let u = rng.gen::<f64>() * total;
                        cum.partition_point(|&c| c <= u).min(cum.len() - 1)
                    })
                    .collect()
            }
        }
    }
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
    let b = Batches {
        data,
        od: data.obs_dim(),
        ad: data.act_dim(),
    };
    let (o, a) = b.gather(&idx, false);
    let x = pi.obs_tensor(o.view())?;
    let at = farl_models::nn::mat_from_view(pi.dev(), a.view());
    let lp = pi.dist(x).log_prob(&at).as_vec();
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
    if data.len() < 2 {
        return Err(Error::Config {
            context: "uni-o4".into(),
            message: format!("needs at least 2 transitions, got {}", data.len()),
        });
    }
    if !(cfg.bc_switch_weight.is_finite() && cfg.bc_switch_weight > 0.0) {
        return Err(Error::Config {
            context: "uni-o4".into(),
            message: format!(
                "bc_switch_weight must be a positive number, got {}",
                cfg.bc_switch_weight
            ),
        });
    }
    let (od, ad) = (data.obs_dim(), data.act_dim());
    let n = data.len();
    let b = Batches { data, od, ad };
    let mut rng = rng_from_seed(seed);
    let mut metrics = Metrics::new();

    // 1a. V(s) ← discounted MC return.
    let returns = mc_returns(data, cfg.gamma, cfg.reward_scale);
    let mut value = ValueNet::new(
        ValueNetConfig::new(od)
            .hidden(&cfg.value_hidden)
            .normalizer(norm.clone()),
        derive_seed(seed, 1),
    )?;
    let mut adam = Adam::new(AdamConfig::default().lr(cfg.value_lr));
    let dev = value.dev().clone();
    let mut vloss = TailMean::over_last(LOSS_WINDOW, cfg.value_steps);
    for step in 0..cfg.value_steps {
        let idx = sample_idx(&mut rng, n, cfg.batch);
        let (o, _) = b.gather(&idx, false);
        let y = dev.tensor_from_vec(idx.iter().map(|&i| returns[i]).collect(), (idx.len(), 1));
        let v = value.forward(trace(value.obs_tensor(o.view())?));
        let loss = (v - y).square().mean();
        vloss.record(step, loss.array());
        let mut g = loss.backward();
        adam.step(value.store_mut(), &mut g);
    }
    let vloss = vloss.mean();
    metrics.insert("value/mse", vloss);
    log(&format!(
        "V fitted: mse {vloss:.4} (mean of the last {LOSS_WINDOW} batches)"
    ));

    // 1b. Q(s, a) ← r + γ Q'(s', a') (SARSA, twin, Polyak target).
    let (next_idx, bootstrap_v) = sarsa_links(data, &value)?;
    let qcfg = QNetConfig::new(od, ad)
        .hidden(&cfg.value_hidden)
        .normalizer(norm.clone());
    let mut q = QNet::new(qcfg.clone(), derive_seed(seed, 2))?;
    let mut q_target = QNet::new(qcfg, derive_seed(seed, 2))?;
    q_target.store_mut().copy_from_store(q.store())?;
    let qids: Vec<_> = q.store().ids().collect();
    let mut adam = Adam::new(AdamConfig::default().lr(cfg.value_lr));
    let rewards = data.rewards();
    let mut qloss = TailMean::over_last(LOSS_WINDOW, cfg.q_steps);
    for step in 0..cfg.q_steps {
        let idx = sample_idx(&mut rng, n, cfg.batch);
        let (o, a) = b.gather(&idx, false);
        let nxt: Vec<usize> = idx.iter().map(|&i| next_idx[i].unwrap_or(i)).collect();
        let (o2, a2) = b.gather(&nxt, false);
        let q_next = q_target.predict_min(o2.view(), a2.view())?;
        let y: Vec<f32> = idx
            .iter()
            .zip(&q_next)
            .map(|(&i, &qn)| {
                let r = cfg.reward_scale * rewards[i];
                match (next_idx[i], data.terminated()[i]) {
                    (_, true) => r,
                    (Some(_), false) => r + cfg.gamma * qn,
                    (None, false) => r + cfg.gamma * bootstrap_v[i],
                }
            })
            .collect();
        let yt = dev.tensor_from_vec(y, (idx.len(), 1));
        let outs = q.forward_all(trace(q.input_tensor(o.view(), a.view())?));
        let mut loss: Option<Tensor<(), f32, Cpu, _>> = None;
        for out in outs {
            let l = (out - yt.clone()).square().mean();
            loss = Some(match loss {
                None => l,
                Some(acc) => acc + l,
            });
        }
        let loss = loss.expect("at least one member");
        qloss.record(step, loss.array());
        let mut g = loss.backward();
        adam.step(q.store_mut(), &mut g);
        polyak_update(q_target.store_mut(), &qids, q.store(), &qids, cfg.tau);
    }
    let qloss = qloss.mean();
    metrics.insert("q/mse", qloss);
    log(&format!(
        "Q fitted (SARSA): TD mse {qloss:.4} (sum over the twins, mean of the last {LOSS_WINDOW} batches)"
    ));

    // 2. Ensemble BC with the diversity term.
    let members = cfg.members.max(1);
    let policy_norm = norm.clone().ignoring(&cfg.policy_ignored_obs);
    let mut pis: Vec<GaussianPolicy> = (0..members)
        .map(|m| {
            GaussianPolicy::try_new(
                GaussianPolicyConfig::new(od, ad)
                    .hidden(&cfg.policy_hidden)
                    .normalizer(policy_norm.clone()),
                derive_seed(seed, 10 + m as u64),
            )
        })
        .collect::<std::result::Result<_, _>>()?;
    metrics.insert("bc/loglik_before", mean_log_likelihood(&pis[0], data)?);
    let mut adams: Vec<Adam> = (0..members)
        .map(|_| Adam::new(AdamConfig::default().lr(cfg.bc_lr)))
        .collect();
    let mut bc_loss = 0.0;
    let bc_rows = RowSampler::for_switches(
        data,
        cfg.bc_switch_weight,
        cfg.bc_switch_window,
        cfg.bc_switch_fraction,
    );
    for step in 0..cfg.bc_steps {
        let lr = linear_decay(cfg.bc_lr, cfg.bc_lr_end_fraction, step, cfg.bc_steps);
        for adam in &mut adams {
            adam.cfg.lr = lr;
        }
        let idx = bc_rows.sample(&mut rng, cfg.batch);
        let (o, a) = b.gather(&idx, false);
        let x = pis[0].obs_tensor(o.view())?;
        let at = farl_models::nn::mat_from_view(&dev, a.view());
        let lps: Vec<Vec<f32>> = pis
            .iter()
            .map(|p| p.dist(x.clone()).log_prob(&at).as_vec())
            .collect();
        bc_loss = 0.0;
        for (i, p) in pis.iter_mut().enumerate() {
            // Per-row weight: the α terms cancel for the member that is already the most likely.
            let w: Vec<f32> = (0..idx.len())
                .map(|r| {
                    let best = (0..members)
                        .max_by(|&j, &k| lps[j][r].total_cmp(&lps[k][r]))
                        .expect("members");
                    if best == i {
                        1.0
                    } else {
                        1.0 + cfg.alpha
                    }
                })
                .collect();
            let wt = dev.tensor_from_vec(w, (idx.len(), 1));
            let lp = p.dist(trace(x.clone())).log_prob(&at);
            let loss = (lp * wt).mean().negate();
            bc_loss += loss.array() / members as f32;
            let mut g = loss.backward();
            adams[i].step(p.store_mut(), &mut g);
        }
    }
    let ll_bc: Vec<f64> = pis
        .iter()
        .map(|p| mean_log_likelihood(p, data))
        .collect::<Result<_>>()?;
    metrics.insert("bc/loss", bc_loss as f64);
    metrics.insert(
        "bc/loglik_after",
        ll_bc.iter().sum::<f64>() / ll_bc.len() as f64,
    );
    log(&format!(
        "BC ensemble of {members}: log-likelihood {:.2} -> {:.2}",
        metrics.get("bc/loglik_before").unwrap_or(0.0),
        metrics.get("bc/loglik_after").unwrap_or(0.0)
    ));

    // 3. Dynamics ensemble for OPE.
    let mut dyn_cfg = DynamicsEnsembleConfig::new(od, ad);
    dyn_cfg.members = 3;
    dyn_cfg.hidden = vec![200, 200];
    dyn_cfg.normalizer = Some(norm.clone());
    let mut dynamics = DynamicsEnsemble::new(dyn_cfg, derive_seed(seed, 3))?;
    let mut dyn_loss = 0.0;
    if cfg.improve_steps > 0 {
        for _ in 0..cfg.dyn_steps {
            let idx = sample_idx(&mut rng, n, cfg.batch);
            let (o, a) = b.gather(&idx, false);
            let (o2, _) = b.gather(&idx, true);
            let r: Vec<f32> = idx.iter().map(|&i| rewards[i] * cfg.reward_scale).collect();
            dyn_loss = dynamics.train_step(
                o.view(),
                a.view(),
                o2.view(),
                ndarray::ArrayView1::from(&r),
            )?;
        }
        metrics.insert("dynamics/mse", dyn_loss as f64);
        log(&format!("dynamics ensemble fitted: mse {dyn_loss:.4}"));
    }

    // 4. OPE-gated PPO-clip improvement, per member.
    let starts = ope_start_states(data, cfg.ope_starts, &mut rng);
    let mut best_member = 0;
    let mut best_score = f32::NEG_INFINITY;
    let mut handed: Vec<(GaussianPolicy, f32)> = Vec::with_capacity(members);
    for (m, pi_bc) in pis.into_iter().enumerate() {
        let base = ope_score(&pi_bc, &dynamics, &q, &starts, cfg.ope_horizon)?;
        let mut best = base;
        let mut pi_old = pi_bc.clone();
        let mut pi = pi_bc;
        let mut adam = Adam::new(
            AdamConfig::default()
                .lr(cfg.improve_lr)
                .clip(cfg.max_grad_norm),
        );
        let mut accepted = 0;
        for k in 0..cfg.improve_steps {
            adam.cfg.lr = linear_decay(cfg.improve_lr, 0.0, k, cfg.improve_steps);
            let clip = linear_decay(cfg.clip, 0.0, k, cfg.improve_steps);
            let idx = sample_idx(&mut rng, n, cfg.improve_batch);
            let (o, _) = b.gather(&idx, false);
            let rows = idx.len();
            let mut a = Array2::zeros((rows, ad));
            pi_old.act_batch(o.view(), ActMode::Sample, &mut rng, a.view_mut())?;
            let at = farl_models::nn::mat_from_view(&dev, a.view());
            let x = pi.obs_tensor(o.view())?;
            let old_lp = pi_old.dist(x.clone()).log_prob(&at);
            let qv = q.predict_min(o.view(), a.view())?;
            let vv = value.predict(o.view())?;
            let mut adv: Vec<f32> = qv.iter().zip(&vv).map(|(q, v)| q - v).collect();
            crate::gae::normalize_advantages(&mut adv);
            let adv_t = dev.tensor_from_vec(adv, (rows, 1));
            let ratio = (pi.dist(trace(x)).log_prob(&at) - old_lp)
                .clamp(-crate::ppo::MAX_LOG_RATIO, crate::ppo::MAX_LOG_RATIO)
                .exp();
            let s1 = ratio.with_empty_tape() * adv_t.clone();
            let s2 = ratio.clamp(1.0 - clip, 1.0 + clip) * adv_t;
            let loss = s1.minimum(s2).mean().negate();
            let mut g = loss.backward();
            adam.step(pi.store_mut(), &mut g);
            if (k + 1) % cfg.ope_every.max(1) == 0 || k + 1 == cfg.improve_steps {
                let s = ope_score(&pi, &dynamics, &q, &starts, cfg.ope_horizon)?;
                if s > best {
                    best = s;
                    pi_old = pi.clone();
                    accepted += 1;
                }
            }
        }
        metrics.insert(format!("ope/member{m}_bc"), base as f64);
        metrics.insert(format!("ope/member{m}_final"), best as f64);
        metrics.insert(format!("ope/member{m}_accepted"), accepted as f64);
        // How far the improvement moved the member from the demos' actions: the OPE gate scores
        // with the same Q that the update climbs, so it cannot see Q being exploited off the data.
        let ll = mean_log_likelihood(&pi_old, data)?;
        metrics.insert(format!("ope/member{m}_loglik"), ll);
        log(&format!(
            "member {m}: OPE {base:.3} -> {best:.3} ({accepted} accepted updates), log-likelihood {:.2} -> {ll:.2}",
            ll_bc[m]
        ));
        if best > best_score {
            best_score = best;
            best_member = m;
        }
        handed.push((pi_old, best));
    }
    metrics.insert("handover/member", best_member as f64);
    metrics.insert("handover/ope", best_score as f64);
    let policy = handed[best_member].0.clone();
    metrics.insert("policy/loglik", mean_log_likelihood(&policy, data)?);
    Ok(UniO4Output {
        policy,
        members: handed,
        value,
        q,
        metrics,
    })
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

    /// One episode of a 1-D demonstrator that pushes at −0.5 for 20 steps, then switches to +0.5,
    /// with alternating ±0.2 "noise" on top.
    fn switching_demo() -> Dataset {
        let mut d = Dataset::new("switch", 1, 1);
        for t in 0..40u32 {
            let plan = if t < 20 { -0.5 } else { 0.5 };
            let noise = if t % 2 == 0 { 0.2 } else { -0.2 };
            d.push(TransitionRef {
                obs: &[t as f32],
                action: &[plan + noise],
                reward: 0.0,
                cost: 0.0,
                next_obs: &[t as f32 + 1.0],
                terminated: false,
                truncated: t == 39,
                episode: 0,
                kind: DemoKind::Task,
            })
            .unwrap();
        }
        d
    }

    #[test]
    fn switch_scores_peak_where_the_plan_switches_not_at_the_noise() {
        let data = switching_demo();
        let s = switch_scores(&data, 4);
        let peak = (0..s.len()).max_by(|&a, &b| s[a].total_cmp(&s[b])).unwrap();
        assert_eq!(peak, 20, "scores {s:?}");
        // Both windows of 4 hold two +0.2 and two −0.2: the noise cancels, the plan's jump is 1.
        assert!((s[20] - 1.0).abs() < 1e-6, "{}", s[20]);
        // Far from the switch, only the noise's imbalance over odd windows is left.
        assert!(s[10] < 1e-6 && s[30] < 1e-6, "{} {}", s[10], s[30]);
        assert_eq!(s[0], 0.0);
    }

    #[test]
    fn bc_rows_near_a_switch_are_drawn_as_often_as_their_weight_says() {
        let data = switching_demo();
        let mut rng = rng_from_seed(5);
        // The top 7.5% of 40 rows: the 3 with the highest scores, steps 19–21 (1 at the switch,
        // 0.75 on each side).
        let sampler = RowSampler::for_switches(&data, 9.0, 4, 0.075);
        let draws = sampler.sample(&mut rng, 100_000);
        let boosted = draws.iter().filter(|&&i| (19..=21).contains(&i)).count();
        // 3 rows × 9 against 37 rows × 1.
        let share = boosted as f64 / draws.len() as f64;
        assert!((share - 27.0 / 64.0).abs() < 0.01, "boosted share {share}");
        assert!(draws.iter().all(|&i| i < data.len()));
        assert!(matches!(
            RowSampler::for_switches(&data, 1.0, 4, 0.1),
            RowSampler::Uniform(40)
        ));
    }

    #[test]
    fn a_non_positive_switch_weight_is_refused_by_name() {
        let data = reach_demos(2, 1);
        let cfg = UniO4Config {
            bc_switch_weight: 0.0,
            ..UniO4Config::default()
        };
        let err = train(&data, &data.obs_normalizer(), &cfg, 1, &mut |_| {})
            .err()
            .expect("refused");
        assert!(err.to_string().contains("bc_switch_weight"), "{err}");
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
