//! Epochs of shuffled minibatches over a full rollout, the update loop online PPO and its
//! safe-RL variants share. Each epoch shuffles the rows; each minibatch takes one PPO-clip step of
//! the actor ([`crate::clip::actor_step`]) and one regression step ½·E[(V(s) − target)²] of each
//! critic. `target_kl` stops the epochs early once an epoch's mean approximate KL exceeds it.
//!
//! Actor and critics share the minibatches but no parameters, so the critics' epoch runs on a
//! second thread while the actor's runs on the caller's: the same updates in the same order as one
//! after the other, bit for bit. The actor's steps (without a penalty term) split each minibatch
//! in halves on rayon's pool ([`crate::clip::actor_step_halves`]), so the actor, about twice the
//! critic's work, does not leave a core idle once the critics are done.

use dfdx::prelude::*;
use farl_core::rng::FarlRng;
use farl_core::{Error, Metrics, Result};
use farl_models::nets::{GaussianPolicy, ValueNet};
use farl_models::nn::{trace, Adam};
use ndarray::ArrayView2;
use rand::seq::SliceRandom;

use crate::clip::{actor_step, actor_step_halves, ActorBatch, RatioPenalty, UpdateStats};
use crate::ppo::PpoConfig;
use crate::rollout::RolloutBuffer;

/// What the actor's PPO-clip steps optimise: the clipped surrogate on per-row advantages, plus an
/// optional term.
pub struct Objective<'a> {
    /// The surrogate's advantage per rollout row.
    pub advantages: &'a [f32],
    /// A term added to the surrogate (P3O's cost penalty), if any.
    pub penalty: Option<&'a mut dyn RatioPenalty>,
}

impl<'a> Objective<'a> {
    /// The clipped surrogate on `advantages` alone.
    pub fn clip(advantages: &'a [f32]) -> Self {
        Self {
            advantages,
            penalty: None,
        }
    }
}

/// The actor's part of an update: its network, its optimiser and what it optimises.
pub struct ActorFit<'a> {
    /// The policy.
    pub net: &'a mut GaussianPolicy,
    /// Its optimiser.
    pub adam: &'a mut Adam,
    /// Its objective.
    pub objective: Objective<'a>,
}

/// One critic's part of an update.
pub struct CriticFit<'a> {
    /// The critic.
    pub net: &'a mut ValueNet,
    /// Its optimiser.
    pub adam: &'a mut Adam,
    /// Its regression target per rollout row.
    pub targets: &'a [f32],
    /// The metric its mean minibatch loss is reported as.
    pub metric: &'static str,
}

/// Copies rows `idx` of a flat `(?, width)` buffer into `out` (its storage is reused).
pub fn gather(src: &[f32], width: usize, idx: &[usize], out: &mut Vec<f32>) {
    out.clear();
    for &i in idx {
        out.extend_from_slice(&src[i * width..(i + 1) * width]);
    }
}

/// Runs `cfg.epochs` epochs of `cfg.minibatch`-row minibatches over `buf`, shuffled with `rng`,
/// stepping the actor (if any) and every critic on each. Returns the critics' mean losses and,
/// with an actor, the [`UpdateStats`] means.
pub fn fit(
    cfg: &PpoConfig,
    rng: &mut FarlRng,
    buf: &RolloutBuffer,
    mut actor: Option<ActorFit<'_>>,
    critics: &mut [CriticFit<'_>],
) -> Result<Metrics> {
    let n = buf.len();
    if n == 0 {
        return Err(Error::Unsupported {
            component: "ppo epochs".into(),
            operation: "an update of an empty rollout".into(),
        });
    }
    let mb = cfg.minibatch.clamp(1, n);
    let mut idx: Vec<usize> = (0..n).collect();
    let (mut actor_rows, mut critic_rows) = (ActorRows::default(), CriticRows::default());
    let mut stats = UpdateStats::default();
    let mut critic_sums = vec![0.0f64; critics.len()];
    let mut batches = 0usize;
    for _ in 0..cfg.epochs {
        idx.shuffle(rng);
        let epoch_kl = std::thread::scope(|scope| -> Result<Option<f32>> {
            let job = scope
                .spawn(|| critic_epoch(critics, buf, &idx, mb, &mut critic_rows, &mut critic_sums));
            let kl = match actor.as_mut() {
                Some(a) => Some(actor_epoch(
                    a,
                    cfg,
                    buf,
                    &idx,
                    mb,
                    &mut actor_rows,
                    &mut stats,
                )?),
                None => None,
            };
            job.join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic))?;
            Ok(kl)
        })?;
        batches += n.div_ceil(mb);
        if let (Some(t), Some(kl)) = (cfg.target_kl, epoch_kl) {
            if kl > t {
                break;
            }
        }
    }
    let mut m = Metrics::new();
    for (c, sum) in critics.iter().zip(&critic_sums) {
        m.insert(c.metric, sum / batches as f64);
    }
    if actor.is_some() {
        stats.write(&mut m);
    }
    Ok(m)
}

/// Gather buffers of the actor's minibatches, kept across minibatches and epochs.
#[derive(Default)]
struct ActorRows {
    obs: Vec<f32>,
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    advantages: Vec<f32>,
    weights: Vec<f32>,
}

/// One epoch of actor steps over the minibatches of `idx`; returns the epoch's mean approximate
/// KL.
fn actor_epoch(
    fit: &mut ActorFit<'_>,
    cfg: &PpoConfig,
    buf: &RolloutBuffer,
    idx: &[usize],
    mb: usize,
    s: &mut ActorRows,
    stats: &mut UpdateStats,
) -> Result<f32> {
    let (od, ad) = (buf.obs_dim(), buf.act_dim());
    let (mut kl, mut steps) = (0.0f32, 0usize);
    for chunk in idx.chunks(mb) {
        gather(&buf.obs, od, chunk, &mut s.obs);
        gather(&buf.actions, ad, chunk, &mut s.actions);
        gather(&buf.log_probs, 1, chunk, &mut s.log_probs);
        gather(fit.objective.advantages, 1, chunk, &mut s.advantages);
        gather(&buf.actor_weights, 1, chunk, &mut s.weights);
        let batch = ActorBatch {
            rows: chunk,
            obs: ArrayView2::from_shape((chunk.len(), od), &s.obs[..]).expect("gathered rows"),
            actions: &s.actions,
            old_log_probs: &s.log_probs,
            advantages: &s.advantages,
            weights: &s.weights,
        };
        let step = match fit.objective.penalty.as_deref_mut() {
            None => actor_step_halves(fit.net, fit.adam, &batch, cfg.clip, cfg.ent_coef)?,
            penalty => actor_step(fit.net, fit.adam, &batch, cfg.clip, cfg.ent_coef, penalty)?,
        };
        stats.add(&step);
        kl += step.policy.approx_kl;
        steps += 1;
    }
    Ok(kl / steps.max(1) as f32)
}

/// Gather buffers of the critics' minibatches.
#[derive(Default)]
struct CriticRows {
    obs: Vec<f32>,
    targets: Vec<f32>,
}

/// One epoch of every critic's regression steps over the minibatches of `idx`, adding each
/// minibatch loss to the critic's entry of `sums`.
fn critic_epoch(
    critics: &mut [CriticFit<'_>],
    buf: &RolloutBuffer,
    idx: &[usize],
    mb: usize,
    s: &mut CriticRows,
    sums: &mut [f64],
) -> Result<()> {
    let od = buf.obs_dim();
    for chunk in idx.chunks(mb) {
        gather(&buf.obs, od, chunk, &mut s.obs);
        let obs_v = ArrayView2::from_shape((chunk.len(), od), &s.obs[..]).expect("gathered rows");
        for (c, sum) in critics.iter_mut().zip(sums.iter_mut()) {
            gather(c.targets, 1, chunk, &mut s.targets);
            *sum += regression_step(c, obs_v, &s.targets)? as f64;
        }
    }
    Ok(())
}

/// One Adam step of a critic on ½·E[(V(s) − target)²]; returns the loss.
fn regression_step(c: &mut CriticFit<'_>, obs: ArrayView2<'_, f32>, target: &[f32]) -> Result<f32> {
    let x = c.net.obs_tensor(obs)?;
    let t = c
        .net
        .dev()
        .tensor_from_vec(target.to_vec(), (target.len(), 1));
    let v = c.net.forward(trace(x));
    let loss = (v - t).square().mean() * 0.5;
    let value = loss.array();
    let mut grads = loss.backward();
    c.adam.step(c.net.store_mut(), &mut grads);
    Ok(value)
}
