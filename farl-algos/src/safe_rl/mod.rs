//! Safe-RL baselines fine-tuning the same pre-trained policy (DESIGN §5.5): [`ppo_lag`]
//! (PPO-Lagrangian), [`p3o`] (penalised PPO) and [`cpo`] (constrained policy optimisation).
//!
//! All three share PPO's rollout machinery — the [`RolloutBuffer`], [`compute_gae`], the reward
//! scale, advantage normalisation and PPO's hyperparameters ([`PpoConfig`]) — and add what a
//! constrained MDP needs on top, kept here in one place ([`SafeRlCore`]): a cost critic V_c(s), cost
//! advantages from GAE over the per-step failure indicator, and the mean episode cost J_c of the
//! rollout, compared against the budget `cost_limit`.

pub mod cpo;
pub mod p3o;
pub mod ppo_lag;

use std::path::Path;

use dfdx::prelude::*;
use farl_core::rng::{derive_seed, rng_from_seed, FarlRng};
use farl_core::{BuildContext, Error, Metrics, Policy, Result, StepBatch};
use farl_models::checkpoint::Checkpoint;
use farl_models::nets::{GaussianPolicy, ValueNet, ValueNetConfig};
use farl_models::nn::{mat_from_view, trace, Adam, AdamConfig, Mat, Tp};
use ndarray::ArrayView2;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::artifacts::{require_artifacts, Manifest, TASK_ACTOR, TASK_VALUE};
use crate::gae::{compute_gae, normalize_advantages, GaeParams};
use crate::normalize::RewardScale;
use crate::ppo::{PpoConfig, PpoLearner, MAX_LOG_RATIO};
use crate::rollout::RolloutBuffer;

/// Checkpoint of the cost critic V_c, written next to the actor and reward critic.
pub const COST_VALUE: &str = "cost_value.ckpt";

/// The constrained-MDP options every safe-RL learner shares.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CostConfig {
    /// Episode cost budget d: the mean number of failure steps per episode allowed.
    pub cost_limit: f32,
    /// Learning rate of the cost critic V_c.
    pub lr_cost_critic: f32,
}

impl Default for CostConfig {
    fn default() -> Self {
        Self {
            cost_limit: 0.0,
            lr_cost_critic: 2e-4,
        }
    }
}

/// Mean cost of the episodes that ended during one rollout, tracked step by step.
#[derive(Clone, Debug, Default)]
pub struct EpisodeCosts {
    running: Vec<f32>,
    finished_sum: f64,
    finished: usize,
}

impl EpisodeCosts {
    /// Adds one vectorised step's costs; episode ends (terminated or truncated) close a sum.
    pub fn push(&mut self, costs: &[f32], terminated: &[bool], truncated: &[bool]) {
        if self.running.len() != costs.len() {
            self.running = vec![0.0; costs.len()];
        }
        for i in 0..costs.len() {
            self.running[i] += costs[i];
            if terminated[i] || truncated[i] {
                self.finished_sum += self.running[i] as f64;
                self.finished += 1;
                self.running[i] = 0.0;
            }
        }
    }

    /// J_c: the mean cost of the episodes finished since the last [`EpisodeCosts::reset_finished`];
    /// when none finished (rollouts shorter than an episode), the mean running cost, a lower bound.
    pub fn mean(&self) -> f32 {
        if self.finished > 0 {
            (self.finished_sum / self.finished as f64) as f32
        } else if self.running.is_empty() {
            0.0
        } else {
            self.running.iter().sum::<f32>() / self.running.len() as f32
        }
    }

    /// Episodes finished since the last reset.
    pub fn finished(&self) -> usize {
        self.finished
    }

    /// Starts a new rollout's statistics (running episodes carry on).
    pub fn reset_finished(&mut self) {
        self.finished_sum = 0.0;
        self.finished = 0;
    }
}

/// Reward and cost advantages of one full rollout.
#[derive(Clone, Debug)]
pub struct Advantages {
    /// Normalised reward advantages.
    pub reward: Vec<f32>,
    /// Reward critic targets (λ-returns of scaled rewards).
    pub reward_ret: Vec<f32>,
    /// Centred (not scaled) cost advantages, so their size still means "cost".
    pub cost: Vec<f32>,
    /// Cost critic targets.
    pub cost_ret: Vec<f32>,
    /// J_c, the rollout's mean episode cost.
    pub ep_cost: f32,
}

/// How the actor is trained in [`SafeRlCore::epochs`].
#[derive(Clone, Copy, Debug)]
pub enum ActorObjective<'a> {
    /// PPO-clip on the given per-sample advantages (PPO-Lagrangian passes (A_r − λA_c)/(1+λ)).
    Clip(&'a [f32]),
    /// P3O: PPO-clip on the reward advantages plus κ·ReLU(cost surrogate + J_c − d).
    P3o {
        /// κ.
        kappa: f32,
        /// J_c − d.
        excess: f32,
    },
    /// No actor step (CPO moves the actor itself and only fits the critics here).
    None,
}

/// Actor, reward and cost critics, optimisers, rollout buffer and episode-cost tracking of a
/// safe-RL learner.
pub struct SafeRlCore {
    /// PPO hyperparameters (rollout size, epochs, clip, learning rates, γ, λ).
    pub ppo: PpoConfig,
    /// Budget and cost critic options.
    pub cost: CostConfig,
    /// The task policy being fine-tuned.
    pub actor: GaussianPolicy,
    /// V(s) of the scaled reward.
    pub critic: ValueNet,
    /// V_c(s) of the cost.
    pub cost_critic: ValueNet,
    adam_actor: Adam,
    adam_critic: Adam,
    adam_cost: Adam,
    buf: Option<RolloutBuffer>,
    cost_values: Vec<f32>,
    ep_costs: EpisodeCosts,
    rng: FarlRng,
    /// Updates done.
    pub updates: u64,
}

impl SafeRlCore {
    /// A core around a pre-trained actor and critic; the cost critic starts fresh with the reward
    /// critic's architecture and observation normaliser (no cost critic is pre-trained).
    pub fn new(
        ppo: PpoConfig,
        cost: CostConfig,
        actor: GaussianPolicy,
        critic: ValueNet,
        seed: u64,
    ) -> Result<Self> {
        let vc = critic.config();
        let mut ccfg = ValueNetConfig::new(vc.obs_dim).hidden(&vc.hidden);
        ccfg.activation = vc.activation;
        ccfg.normalizer = vc.normalizer.clone();
        let cost_critic = ValueNet::new(ccfg, derive_seed(seed, 11))?;
        let adam = |lr| Adam::new(AdamConfig::default().lr(lr).clip(ppo.max_grad_norm));
        Ok(Self {
            adam_actor: adam(ppo.lr_actor),
            adam_critic: adam(ppo.lr_critic),
            adam_cost: adam(cost.lr_cost_critic),
            ppo,
            cost,
            actor,
            critic,
            cost_critic,
            buf: None,
            cost_values: Vec::new(),
            ep_costs: EpisodeCosts::default(),
            rng: rng_from_seed(seed),
            updates: 0,
        })
    }

    /// Fresh networks (tests; runs without pre-trained artifacts), built the way PPO builds them.
    pub fn from_scratch(
        ppo: PpoConfig,
        cost: CostConfig,
        obs_dim: usize,
        act_dim: usize,
        seed: u64,
    ) -> Result<Self> {
        let p = PpoLearner::from_scratch(ppo.clone(), obs_dim, act_dim, seed)?;
        let (actor, critic) = p.into_networks();
        Self::new(ppo, cost, actor, critic, seed)
    }

    /// Builds the core from a registry context: the pre-trained actor and V when artifacts are
    /// given, fresh networks otherwise.
    pub fn from_context(
        ppo: PpoConfig,
        cost: CostConfig,
        ctx: &BuildContext,
        component: &str,
    ) -> Result<Self> {
        let spec = ctx.require_spec(component)?;
        match &ctx.artifacts {
            Some(_) => {
                let dir = require_artifacts(ctx, component)?;
                let m = Manifest::load(&dir)?;
                m.check_dims(spec.obs_dim, spec.act_dim, component)?;
                let actor = GaussianPolicy::load(dir.join(TASK_ACTOR))?;
                let critic = ValueNet::load(dir.join(TASK_VALUE))?;
                Self::new(ppo, cost, actor, critic, ctx.seed)
            }
            None => Self::from_scratch(ppo, cost, spec.obs_dim, spec.act_dim, ctx.seed),
        }
    }

    /// Records one executed step (log-probs and both values at collection time).
    pub fn observe(&mut self, b: &StepBatch<'_>) -> Result<()> {
        let n = b.obs.nrows();
        if self.buf.as_ref().is_none_or(|buf| buf.n_envs() != n) {
            let steps = self.ppo.rollout_steps.div_ceil(n.max(1)).max(1);
            self.buf = Some(RolloutBuffer::new(
                n,
                steps,
                self.actor.obs_dim(),
                self.actor.act_dim(),
            ));
            self.cost_values.clear();
        }
        let x = self.actor.obs_tensor(b.obs)?;
        let a = mat_from_view(self.actor.dev(), b.actions);
        let lp = self.actor.dist(x).log_prob(&a).as_vec();
        let v = self.critic.predict(b.obs)?;
        let vc = self.cost_critic.predict(b.obs)?;
        self.buf.as_mut().expect("just made").push(b, &lp, &v)?;
        self.cost_values.extend_from_slice(&vc);
        self.ep_costs.push(b.costs, b.terminated, b.truncated);
        Ok(())
    }

    /// True when the rollout is full.
    pub fn ready(&self) -> bool {
        self.buf.as_ref().is_some_and(|b| b.is_full())
    }

    /// Refuses an update before a full rollout, naming the learner.
    pub fn check_ready(&self, component: &str) -> Result<()> {
        if self.ready() {
            Ok(())
        } else {
            Err(Error::Unsupported {
                component: component.into(),
                operation: "update before a full rollout".into(),
            })
        }
    }

    /// The full rollout (only between a full `observe` and `finish_update`).
    pub fn buffer(&self) -> &RolloutBuffer {
        self.buf.as_ref().expect("rollout collected")
    }

    /// Reward and cost advantages, critic targets and J_c of the full rollout.
    pub fn advantages(&self) -> Result<Advantages> {
        let buf = self.buffer();
        let n = buf.len();
        let gae = GaeParams {
            gamma: self.ppo.gamma,
            lambda: self.ppo.lambda,
        };
        let next_v = self.critic.predict(buf.next_obs_view())?;
        let next_vc = self.cost_critic.predict(buf.next_obs_view())?;
        let mut rewards = vec![0.0; n];
        RewardScale(self.ppo.reward_scale).apply(&buf.rewards[..n], &mut rewards);
        let (mut adv, mut ret) = (vec![0.0; n], vec![0.0; n]);
        compute_gae(
            gae,
            buf.n_envs(),
            &rewards,
            &buf.values[..n],
            &next_v,
            &buf.terminated[..n],
            &buf.truncated[..n],
            &mut adv,
            &mut ret,
        );
        normalize_advantages(&mut adv);
        let (mut cadv, mut cret) = (vec![0.0; n], vec![0.0; n]);
        compute_gae(
            gae,
            buf.n_envs(),
            &buf.costs[..n],
            &self.cost_values[..n],
            &next_vc,
            &buf.terminated[..n],
            &buf.truncated[..n],
            &mut cadv,
            &mut cret,
        );
        let mean = cadv.iter().sum::<f32>() / n.max(1) as f32;
        cadv.iter_mut().for_each(|a| *a -= mean);
        Ok(Advantages {
            reward: adv,
            reward_ret: ret,
            cost: cadv,
            cost_ret: cret,
            ep_cost: self.ep_costs.mean(),
        })
    }

    /// `epochs` passes of shuffled minibatches: the actor step `objective` asks for, then one
    /// regression step of each critic onto its targets. Returns averaged losses.
    pub fn epochs(&mut self, adv: &Advantages, objective: ActorObjective<'_>) -> Result<Metrics> {
        let buf = self.buf.as_ref().expect("rollout collected");
        let n = buf.len();
        let (od, ad) = (self.actor.obs_dim(), self.actor.act_dim());
        let mb = self.ppo.minibatch.clamp(1, n);
        let clip = self.ppo.clip;
        let dev = self.actor.dev().clone();
        let mut idx: Vec<usize> = (0..n).collect();
        let (mut o, mut a, mut lp, mut av, mut cav, mut rv, mut crv) =
            (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
        let mut sums = [0.0f64; 5]; // actor loss, critic loss, cost critic loss, kl, penalty
        let mut batches = 0usize;
        'epochs: for _ in 0..self.ppo.epochs {
            idx.shuffle(&mut self.rng);
            let (mut epoch_kl, mut epoch_batches) = (0.0f32, 0usize);
            for chunk in idx.chunks(mb) {
                let rows = chunk.len();
                gather(&buf.obs, od, chunk, &mut o);
                gather(&buf.actions, ad, chunk, &mut a);
                gather(&buf.log_probs, 1, chunk, &mut lp);
                gather(&adv.cost, 1, chunk, &mut cav);
                gather(&adv.reward_ret, 1, chunk, &mut rv);
                gather(&adv.cost_ret, 1, chunk, &mut crv);
                let obs_v = ArrayView2::from_shape((rows, od), &o[..]).expect("gathered");
                let col = |v: &Vec<f32>| dev.tensor_from_vec(v.clone(), (rows, 1));

                let actor_adv = match objective {
                    ActorObjective::Clip(x) => Some(x),
                    ActorObjective::P3o { .. } => Some(&adv.reward[..]),
                    ActorObjective::None => None,
                };
                if let Some(src) = actor_adv {
                    gather(src, 1, chunk, &mut av);
                    let x = self.actor.obs_tensor(obs_v)?;
                    let act_t = dev.tensor_from_vec(a.clone(), (rows, ad));
                    let (new_lp, ent) = self.actor.dist(trace(x)).log_prob_and_entropy(&act_t);
                    // Shielded steps store recovery actions, which can sit far in the policy's tail.
                    let log_ratio = (new_lp - col(&lp)).clamp(-MAX_LOG_RATIO, MAX_LOG_RATIO);
                    let lr_vals = log_ratio.as_vec();
                    let ratio = log_ratio.exp();
                    let cost_ratio = ratio.with_empty_tape();
                    let mut loss =
                        clip_loss(ratio, col(&av), clip) - ent.mean() * self.ppo.ent_coef;
                    if let ActorObjective::P3o { kappa, excess } = objective {
                        let pen = p3o::penalty(cost_ratio, col(&cav), clip, excess, kappa);
                        sums[4] += pen.array() as f64;
                        loss = loss + pen;
                    }
                    sums[0] += loss.array() as f64;
                    let mut grads = loss.backward();
                    self.adam_actor.step(self.actor.store_mut(), &mut grads);
                    let kl = lr_vals.iter().map(|&l| l.exp() - 1.0 - l).sum::<f32>() / rows as f32;
                    sums[3] += kl as f64;
                    epoch_kl += kl;
                    epoch_batches += 1;
                }

                for (net, adam, target, slot) in [
                    (&mut self.critic, &mut self.adam_critic, &rv, 1),
                    (&mut self.cost_critic, &mut self.adam_cost, &crv, 2),
                ] {
                    let x = net.obs_tensor(obs_v)?;
                    let v = net.forward(trace(x));
                    let vloss = (v - col(target)).square().mean() * 0.5;
                    sums[slot] += vloss.array() as f64;
                    let mut grads = vloss.backward();
                    adam.step(net.store_mut(), &mut grads);
                }
                batches += 1;
            }
            if let (Some(t), true) = (self.ppo.target_kl, epoch_batches > 0) {
                if epoch_kl / epoch_batches as f32 > t {
                    break 'epochs;
                }
            }
        }
        let b = batches.max(1) as f64;
        let mut m = Metrics::new()
            .with("loss/critic", sums[1] / b)
            .with("loss/cost_critic", sums[2] / b);
        if !matches!(objective, ActorObjective::None) {
            m.insert("loss/actor", sums[0] / b);
            m.insert("policy/approx_kl", sums[3] / b);
        }
        if matches!(objective, ActorObjective::P3o { .. }) {
            m.insert("p3o/penalty", sums[4] / b);
        }
        Ok(m)
    }

    /// Ends an update: clears the rollout, starts new episode-cost statistics, and adds the
    /// statistics every safe-RL learner reports.
    pub fn finish_update(&mut self, adv: &Advantages, mut m: Metrics) -> Metrics {
        let buf = self.buf.as_mut().expect("rollout collected");
        m.insert("rollout/shielded_frac", buf.shielded_fraction() as f64);
        m.insert("cost/ep_cost", adv.ep_cost as f64);
        m.insert("cost/limit", self.cost.cost_limit as f64);
        m.insert("cost/episodes", self.ep_costs.finished() as f64);
        buf.clear();
        self.cost_values.clear();
        self.ep_costs.reset_finished();
        self.updates += 1;
        m.insert("updates", self.updates as f64);
        m
    }

    /// Writes actor, reward critic and cost critic into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        self.actor.save(dir.join(TASK_ACTOR))?;
        self.critic.save(dir.join(TASK_VALUE))?;
        Ok(self.cost_critic.save(dir.join(COST_VALUE))?)
    }
}

/// PPO's clipped surrogate as a loss: −E[min(r·A, clip(r, 1±ε)·A)].
pub(crate) fn clip_loss(ratio: Mat<Tp>, adv: Mat, clip: f32) -> Tensor<(), f32, Cpu, Tp> {
    let surr1 = ratio.with_empty_tape() * adv.clone();
    let surr2 = ratio.clamp(1.0 - clip, 1.0 + clip) * adv;
    surr1.minimum(surr2).mean().negate()
}

/// Copies rows `idx` of a flat `(?, width)` buffer into `out`.
fn gather(src: &[f32], width: usize, idx: &[usize], out: &mut Vec<f32>) {
    out.clear();
    for &i in idx {
        out.extend_from_slice(&src[i * width..(i + 1) * width]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use farl_core::registry::build_learner;
    use farl_core::Env;

    #[test]
    fn learners_build_from_the_registry_and_refuse_unknown_keys() {
        let ctx = BuildContext {
            seed: 1,
            env_spec: Some(crate::toy::Reach::new().spec().clone()),
            artifacts: None,
        };
        for name in ["ppo-lag", "p3o", "cpo"] {
            let cfg: toml::Table =
                toml::from_str("[cost]\ncost_limit = 0.5\n[ppo]\nepochs = 3").unwrap();
            let l = build_learner(name, &cfg, &ctx).unwrap();
            assert_eq!(l.policy().obs_dim(), 2);
            let bad: toml::Table = toml::from_str("cost_limt = 0.5").unwrap();
            let err = build_learner(name, &bad, &ctx).err().unwrap().to_string();
            assert!(err.contains("cost_limt"), "{name}: {err}");
        }
        let err = build_learner("cpo", &toml::Table::new(), &BuildContext::with_seed(1))
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("env spec"), "{err}");
    }

    #[test]
    fn episode_costs_average_finished_episodes_and_fall_back_to_running() {
        let mut e = EpisodeCosts::default();
        e.push(&[1.0, 0.0], &[false, false], &[false, false]);
        assert_eq!(e.mean(), 0.5);
        e.push(&[1.0, 0.0], &[true, false], &[false, true]);
        // Env 0 ended with cost 2, env 1 with cost 0.
        assert_eq!((e.mean(), e.finished()), (1.0, 2));
        e.reset_finished();
        e.push(&[1.0, 0.0], &[false, false], &[false, false]);
        assert_eq!(e.mean(), 0.5);
    }
}
