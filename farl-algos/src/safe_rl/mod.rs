//! Safe-RL baselines fine-tuning the same pre-trained policy: [`ppo_lag`] (PPO-Lagrangian),
//! [`p3o`] (penalised PPO) and [`cpo`] (constrained policy optimisation).
//!
//! All three are PPO's machinery — its rollout, reward advantages, hyperparameters
//! ([`PpoConfig`]) and update loop ([`crate::epochs`]) — plus what a constrained MDP needs, kept
//! here in one place ([`SafeRlCore`]): a cost critic V_c(s), cost advantages from GAE over the
//! per-step failure indicator, and the mean episode cost J_c of the rollout, compared against the
//! budget `cost_limit`. A learner is the core and its [`SafeRlAlgorithm`], what one update does
//! with them ([`SafeRlLearner`]).

pub mod cpo;
pub mod p3o;
pub mod ppo_lag;

use std::path::Path;

use farl_core::io::state_file::StateFile;
use farl_core::rng::{derive_seed, rng_from_seed, FarlRng};
use farl_core::{BuildContext, Error, Learner, Metrics, Policy, Result, StepBatch};
use farl_models::checkpoint::Checkpoint;
use farl_models::nets::{GaussianPolicy, ValueNet, ValueNetConfig};
use farl_models::nn::Adam;
use ndarray::{ArrayView2, ArrayViewMut2};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::artifacts::{require_artifacts, Manifest, LEARNER_STATE, TASK_ACTOR, TASK_VALUE};
use crate::epochs::{self, ActorFit, CriticFit, Objective};
use crate::gae::rollout_gae;
use crate::ppo::{reward_advantages, rollout_metrics, PpoConfig, PpoLearner};
use crate::rollout::{Rollout, RolloutBuffer};

/// Checkpoint of the cost critic V_c, written next to the actor and reward critic.
pub const COST_VALUE: &str = "cost_value.ckpt";

/// The constrained-MDP options every safe-RL learner shares.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CostConfig {
    /// Episode cost budget d: the mean number of failure steps per episode allowed (default 0).
    pub cost_limit: f32,
    /// Learning rate of the cost critic V_c (default 2e-4).
    pub lr_cost_critic: f32,
}

impl CostConfig {
    /// Refuses values that would run wrong, naming the key (`context` names the section).
    pub fn validate(&self, context: &str) -> Result<()> {
        let c = farl_core::validate::Checker::new(context);
        c.non_negative("cost.cost_limit", self.cost_limit)?;
        c.positive("cost.lr_cost_critic", self.lr_cost_critic)
    }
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

/// Actor, reward and cost critics, optimisers, rollout and episode-cost tracking of a safe-RL
/// learner.
pub struct SafeRlCore {
    /// PPO hyperparameters (rollout size, epochs, clip, learning rates, γ, λ, shielded steps).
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
    rollout: Rollout,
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
        Ok(Self {
            adam_actor: ppo.adam(ppo.lr_actor),
            adam_critic: ppo.adam(ppo.lr_critic),
            adam_cost: ppo.adam(cost.lr_cost_critic),
            rollout: Rollout::new(ppo.rollout_steps, ppo.shielded_steps),
            ppo,
            cost,
            actor,
            critic,
            cost_critic,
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
        ppo.validate(&format!("{component} [ppo]"))?;
        cost.validate(component)?;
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

    /// Samples this step's proposals, keeping their log-probabilities and both values.
    pub fn act(
        &mut self,
        obs: ArrayView2<'_, f32>,
        rng: &mut dyn RngCore,
        actions_out: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        let critics = [&self.critic, &self.cost_critic];
        self.rollout
            .act(&self.actor, &critics, obs, rng, actions_out)
    }

    /// Records one executed step and its costs.
    pub fn observe(&mut self, b: &StepBatch<'_>) -> Result<()> {
        let critics = [&self.critic, &self.cost_critic];
        self.rollout.observe(&self.actor, &critics, b)?;
        self.ep_costs.push(b.costs, b.terminated, b.truncated);
        Ok(())
    }

    /// True when the rollout is full.
    pub fn ready(&self) -> bool {
        self.rollout.is_full()
    }

    /// The full rollout, or an error naming `component` before it is full.
    pub fn buffer(&self, component: &str) -> Result<&RolloutBuffer> {
        self.rollout.full(component)
    }

    /// Reward and cost advantages, critic targets and J_c of the full rollout.
    pub fn advantages(&self, component: &str) -> Result<Advantages> {
        let buf = self.rollout.full(component)?;
        let n = buf.len();
        let (reward, reward_ret) = reward_advantages(&self.ppo, buf, &self.critic)?;
        let costs = &buf.costs[..n];
        let (mut cost, cost_ret) = rollout_gae(self.ppo.gae(), buf, costs, 1, &self.cost_critic)?;
        let mean = cost.iter().sum::<f32>() / n.max(1) as f32;
        cost.iter_mut().for_each(|a| *a -= mean);
        Ok(Advantages {
            reward,
            reward_ret,
            cost,
            cost_ret,
            ep_cost: self.ep_costs.mean(),
        })
    }

    /// PPO's epochs over the rollout: PPO-clip steps of the actor on `objective` (none: the
    /// critics alone, as CPO moves the actor itself) and regression steps of both critics onto
    /// their targets. Returns the mean losses and statistics.
    pub fn epochs<'o>(
        &'o mut self,
        adv: &'o Advantages,
        objective: Option<Objective<'o>>,
    ) -> Result<Metrics> {
        let buf = self.rollout.full("safe-rl epochs")?;
        let actor = objective.map(|objective| ActorFit {
            net: &mut self.actor,
            adam: &mut self.adam_actor,
            objective,
        });
        let mut critics = [
            CriticFit {
                net: &mut self.critic,
                adam: &mut self.adam_critic,
                targets: &adv.reward_ret,
                metric: "loss/critic",
            },
            CriticFit {
                net: &mut self.cost_critic,
                adam: &mut self.adam_cost,
                targets: &adv.cost_ret,
                metric: "loss/cost_critic",
            },
        ];
        epochs::fit(&self.ppo, &mut self.rng, buf, actor, &mut critics)
    }

    /// Ends an update: clears the rollout, starts new episode-cost statistics, and adds the
    /// statistics every safe-RL learner reports.
    pub fn finish_update(&mut self, adv: &Advantages, mut m: Metrics) -> Metrics {
        if let Ok(buf) = self.rollout.full("safe-rl") {
            rollout_metrics(buf, &adv.reward_ret, &mut m);
        }
        m.insert("cost/ep_cost", adv.ep_cost as f64);
        m.insert("cost/limit", self.cost.cost_limit as f64);
        m.insert("cost/episodes", self.ep_costs.finished() as f64);
        self.rollout.clear();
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

    /// Writes the networks into `dir` and the rest of the core's training state (optimisers,
    /// rollout, episode costs, random stream, update count) into `state`.
    pub fn save_state(&self, dir: &Path, state: &mut StateFile) -> Result<()> {
        self.save(dir)?;
        self.adam_actor.write_state(state, "adam_actor")?;
        self.adam_critic.write_state(state, "adam_critic")?;
        self.adam_cost.write_state(state, "adam_cost")?;
        self.rollout.write_state(state)?;
        state.put("ep_costs.running", &self.ep_costs.running)?;
        state.put("ep_costs.finished_sum", &self.ep_costs.finished_sum)?;
        state.put("ep_costs.finished", &self.ep_costs.finished)?;
        state.put_rng("rng", &self.rng)?;
        state.put("updates", &self.updates)
    }

    /// Restores what [`SafeRlCore::save_state`] wrote.
    pub fn load_state(&mut self, dir: &Path, state: &StateFile) -> Result<()> {
        self.actor.load_weights(dir.join(TASK_ACTOR))?;
        self.critic.load_weights(dir.join(TASK_VALUE))?;
        self.cost_critic.load_weights(dir.join(COST_VALUE))?;
        self.adam_actor
            .read_state(state, "adam_actor", self.actor.store())?;
        self.adam_critic
            .read_state(state, "adam_critic", self.critic.store())?;
        self.adam_cost
            .read_state(state, "adam_cost", self.cost_critic.store())?;
        let dims = (self.actor.obs_dim(), self.actor.act_dim());
        self.rollout.read_state(state, dims, 2)?;
        self.ep_costs = EpisodeCosts {
            running: state.get("ep_costs.running")?,
            finished_sum: state.get("ep_costs.finished_sum")?,
            finished: state.get("ep_costs.finished")?,
        };
        self.rng = state.rng("rng")?;
        self.updates = state.get("updates")?;
        Ok(())
    }
}

/// What one update of a safe-RL learner does with the core's networks.
pub trait SafeRlAlgorithm: Send {
    /// The learner's registry name, in its errors.
    const NAME: &'static str;

    /// Updates the actor and critics from the full rollout's advantages `adv`; returns the
    /// update's metrics.
    fn update(&mut self, core: &mut SafeRlCore, adv: &Advantages) -> Result<Metrics>;

    /// Adds what the algorithm learns beside the core (PPO-Lagrangian's λ) to a saved
    /// session's `state`; the default: nothing.
    fn write_state(&self, state: &mut StateFile) -> Result<()> {
        let _ = state;
        Ok(())
    }

    /// Restores what [`SafeRlAlgorithm::write_state`] wrote; the default: nothing.
    fn read_state(&mut self, state: &StateFile) -> Result<()> {
        let _ = state;
        Ok(())
    }
}

/// A safe-RL learner: the shared core and the algorithm `A` of its updates.
pub struct SafeRlLearner<A> {
    core: SafeRlCore,
    algo: A,
}

impl<A> SafeRlLearner<A> {
    /// A learner of `algo` around a built core.
    pub fn from_parts(core: SafeRlCore, algo: A) -> Self {
        Self { core, algo }
    }

    /// The core.
    pub fn core(&self) -> &SafeRlCore {
        &self.core
    }
}

impl<A: SafeRlAlgorithm> Learner for SafeRlLearner<A> {
    fn policy(&self) -> &dyn Policy {
        &self.core.actor
    }

    fn act(
        &mut self,
        obs: ArrayView2<'_, f32>,
        rng: &mut dyn RngCore,
        actions_out: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        self.core.act(obs, rng, actions_out)
    }

    fn observe(&mut self, b: &StepBatch<'_>) -> Result<()> {
        self.core.observe(b)
    }

    fn ready(&self) -> bool {
        self.core.ready()
    }

    fn update(&mut self) -> Result<Metrics> {
        let adv = self.core.advantages(A::NAME)?;
        let m = self.algo.update(&mut self.core, &adv)?;
        Ok(self.core.finish_update(&adv, m))
    }

    fn save(&self, dir: &Path) -> Result<()> {
        self.core.save(dir)
    }

    fn save_state(&self, dir: &Path) -> Result<()> {
        let mut state = StateFile::new(A::NAME);
        self.core.save_state(dir, &mut state)?;
        self.algo.write_state(&mut state)?;
        state.save(dir.join(LEARNER_STATE))
    }

    fn load_state(&mut self, dir: &Path) -> Result<()> {
        let state = StateFile::load(dir.join(LEARNER_STATE), A::NAME)?;
        self.core.load_state(dir, &state)?;
        self.algo.read_state(&state)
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
