//! Online PPO (Uni-O4's online phase), CleanRL-style: the whole algorithm reads top to bottom here,
//! its hyperparameters in [`PpoConfig`] with their defaults.
//!
//! Actor π and critic V start from the offline Uni-O4 networks (loaded from the pre-trained
//! artifacts); observations are normalised with the offline statistics (inside the networks).
//! Every vectorised step `act` samples the proposals with their log-probabilities and V(s), the
//! runner's shield may replace some of them, and `observe` stores the executed step
//! ([`crate::rollout`]; what the actor learns where the shield took over: [`ShieldedSteps`]).
//! Each full rollout of `rollout_steps` transitions is one update:
//! 1. rewards × `reward_scale`; advantages A and λ-returns R by GAE(γ, λ), bootstrapping at
//!    truncations; A normalised to zero mean and unit std;
//! 2. `epochs` passes of shuffled `minibatch`-row minibatches ([`crate::epochs`]), each one Adam
//!    step of the actor on the clipped surrogate ([`crate::clip`])
//!    L_π = −E_w[min(r·A, clip(r, 1 ± ε)·A)] − c_ent·H,  r = π(a|s) / π_old(a|s),
//!    and one of the critic on L_V = ½·E[(V(s) − R)²].

use std::path::Path;

use farl_core::io::state_file::StateFile;
use farl_core::rng::{rng_from_seed, FarlRng};
use farl_core::{BuildContext, Error, Learner, Metrics, Policy, Result, StepBatch};
use farl_models::checkpoint::Checkpoint;
use farl_models::nets::{GaussianPolicy, GaussianPolicyConfig, StdMode, ValueNet, ValueNetConfig};
use farl_models::nn::{Adam, AdamConfig};
use ndarray::{ArrayView2, ArrayViewMut2};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::artifacts::{require_artifacts, Manifest, LEARNER_STATE, TASK_ACTOR, TASK_VALUE};
use crate::epochs::{self, ActorFit, CriticFit, Objective};
use crate::gae::{normalize_advantages, rollout_gae, GaeParams};
use crate::normalize::RewardScale;
pub use crate::rollout::ShieldedSteps;
use crate::rollout::{Rollout, RolloutBuffer};

/// PPO hyperparameters, with their defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Transitions per rollout, summed over envs (rounded up to a multiple of the env count;
    /// default 2048).
    pub rollout_steps: usize,
    /// Minibatch size (default 256).
    pub minibatch: usize,
    /// Passes over each rollout (default 10).
    pub epochs: usize,
    /// Clip range ε of the ratio (default 0.1).
    pub clip: f32,
    /// Actor learning rate (default 2e-5).
    pub lr_actor: f32,
    /// Critic learning rate (default 2e-4).
    pub lr_critic: f32,
    /// Discount γ (default 0.99).
    pub gamma: f32,
    /// GAE λ (default 0.95).
    pub lambda: f32,
    /// Multiplier on rewards before GAE (default 0.1).
    pub reward_scale: f32,
    /// Global gradient-norm clip (default 0.5).
    pub max_grad_norm: f32,
    /// Entropy bonus coefficient (default 0).
    pub ent_coef: f32,
    /// Stop the epochs of an update early when an epoch's mean approximate KL exceeds this
    /// (default: never).
    pub target_kl: Option<f32>,
    /// Hidden widths of fresh networks, used only without pre-trained artifacts (default 64, 64).
    pub hidden: Vec<usize>,
    /// What the actor learns on a step where the shield replaced its action: `"skip"` (the
    /// default), `"executed"` or `"proposed"` (see [`ShieldedSteps`]).
    pub shielded_steps: ShieldedSteps,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            rollout_steps: 2048,
            minibatch: 256,
            epochs: 10,
            clip: 0.1,
            lr_actor: 2e-5,
            lr_critic: 2e-4,
            gamma: 0.99,
            lambda: 0.95,
            reward_scale: 0.1,
            max_grad_norm: 0.5,
            ent_coef: 0.0,
            target_kl: None,
            hidden: vec![64, 64],
            shielded_steps: ShieldedSteps::Skip,
        }
    }
}

impl PpoConfig {
    /// Refuses values that would run wrong, naming the key and the range (`context` names the section).
    pub fn validate(&self, context: &str) -> Result<()> {
        use farl_core::validate::{Checker, MAX_COUNT};
        let c = Checker::new(context);
        c.count("rollout_steps", self.rollout_steps, 1, MAX_COUNT)?;
        c.count("minibatch", self.minibatch, 1, MAX_COUNT)?;
        c.count("epochs", self.epochs, 1, 10_000)?;
        c.in_half_open("clip", self.clip, 0.0, 1.0)?;
        c.positive("lr_actor", self.lr_actor)?;
        c.positive("lr_critic", self.lr_critic)?;
        c.in_half_open("gamma", self.gamma, 0.0, 1.0)?;
        c.in_range("lambda", self.lambda, 0.0, 1.0)?;
        c.positive("reward_scale", self.reward_scale)?;
        c.positive("max_grad_norm", self.max_grad_norm)?;
        c.non_negative("ent_coef", self.ent_coef)?;
        c.optional(self.target_kl, |k| c.positive("target_kl", k))?;
        c.widths("hidden", &self.hidden)
    }

    /// GAE's parameters.
    pub fn gae(&self) -> GaeParams {
        GaeParams {
            gamma: self.gamma,
            lambda: self.lambda,
        }
    }

    /// An Adam optimiser at learning rate `lr` with this config's gradient-norm clip.
    pub fn adam(&self, lr: f32) -> Adam {
        Adam::new(AdamConfig::default().lr(lr).clip(self.max_grad_norm))
    }
}

/// The PPO learner: actor, critic, their optimisers and the rollout.
pub struct PpoLearner {
    cfg: PpoConfig,
    actor: GaussianPolicy,
    critic: ValueNet,
    adam_actor: Adam,
    adam_critic: Adam,
    rollout: Rollout,
    rng: FarlRng,
    updates: u64,
}

impl PpoLearner {
    /// A learner around given networks (e.g. the offline Uni-O4 actor and V).
    pub fn new(cfg: PpoConfig, actor: GaussianPolicy, critic: ValueNet, seed: u64) -> Self {
        Self {
            adam_actor: cfg.adam(cfg.lr_actor),
            adam_critic: cfg.adam(cfg.lr_critic),
            rollout: Rollout::new(cfg.rollout_steps, cfg.shielded_steps),
            cfg,
            actor,
            critic,
            rng: rng_from_seed(seed),
            updates: 0,
        }
    }

    /// Fresh, randomly initialised networks for an env of these sizes (tests, PPO from scratch).
    pub fn from_scratch(cfg: PpoConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Result<Self> {
        let actor = GaussianPolicy::try_new(
            GaussianPolicyConfig::new(obs_dim, act_dim)
                .hidden(&cfg.hidden)
                .std_mode(StdMode::Parameter),
            farl_core::rng::derive_seed(seed, 1),
        )?;
        let critic = ValueNet::new(
            ValueNetConfig::new(obs_dim).hidden(&cfg.hidden),
            farl_core::rng::derive_seed(seed, 2),
        )?;
        Ok(Self::new(cfg, actor, critic, seed))
    }

    /// The actor.
    pub fn actor(&self) -> &GaussianPolicy {
        &self.actor
    }

    /// The critic.
    pub fn critic(&self) -> &ValueNet {
        &self.critic
    }

    /// The actor and critic, consuming the learner (the safe-RL learners start from PPO's
    /// networks, built the same way).
    pub fn into_networks(self) -> (GaussianPolicy, ValueNet) {
        (self.actor, self.critic)
    }
}

/// Update step 1: normalised GAE advantages of the scaled rewards and the critic's λ-return
/// targets (the critic's values are the rollout's first).
pub(crate) fn reward_advantages(
    cfg: &PpoConfig,
    buf: &RolloutBuffer,
    critic: &ValueNet,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let n = buf.len();
    let mut rewards = vec![0.0; n];
    RewardScale(cfg.reward_scale).apply(&buf.rewards[..n], &mut rewards);
    let (mut adv, ret) = rollout_gae(cfg.gae(), buf, &rewards, 0, critic)?;
    normalize_advantages(&mut adv);
    Ok((adv, ret))
}

/// The rollout's statistics: the fraction of shielded steps and the mean critic target.
pub(crate) fn rollout_metrics(buf: &RolloutBuffer, ret: &[f32], m: &mut Metrics) {
    m.insert("rollout/shielded_frac", buf.shielded_fraction() as f64);
    let mean_target = ret.iter().sum::<f32>() / ret.len().max(1) as f32;
    m.insert("rollout/mean_return_target", mean_target as f64);
    m.insert(
        "value/explained_variance",
        explained_variance(buf.values(0), ret),
    );
    // The Gaussian's entropy is Σ (log σ + ½ ln 2πe): its geometric-mean σ per action dimension.
    if let Some(h) = m.get("policy/entropy") {
        let per_dim = h / buf.act_dim().max(1) as f64;
        m.insert(
            "policy/std",
            (per_dim - 0.5 * (2.0 * std::f64::consts::PI).ln() - 0.5).exp(),
        );
    }
}

/// 1 − Var(targets − predictions) / Var(targets): 1 for a value head that predicts its targets,
/// 0 for one no better than their mean, negative for worse (CleanRL's `explained_var`; NaN
/// when the targets do not vary).
pub(crate) fn explained_variance(predictions: &[f32], targets: &[f32]) -> f64 {
    let var = |xs: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = xs.collect();
        let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
        v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len().max(1) as f64
    };
    let residual = var(&mut predictions.iter().zip(targets).map(|(p, t)| (t - p) as f64));
    let spread = var(&mut targets.iter().map(|&t| t as f64));
    if spread == 0.0 {
        f64::NAN
    } else {
        1.0 - residual / spread
    }
}

impl Learner for PpoLearner {
    fn policy(&self) -> &dyn Policy {
        &self.actor
    }

    fn act(
        &mut self,
        obs: ArrayView2<'_, f32>,
        rng: &mut dyn RngCore,
        actions_out: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        let critics = [&self.critic];
        self.rollout
            .act(&self.actor, &critics, obs, rng, actions_out)
    }

    fn observe(&mut self, b: &StepBatch<'_>) -> Result<()> {
        self.rollout.observe(&self.actor, &[&self.critic], b)
    }

    fn ready(&self) -> bool {
        self.rollout.is_full()
    }

    fn update(&mut self) -> Result<Metrics> {
        let buf = self.rollout.full("ppo")?;
        let (adv, ret) = reward_advantages(&self.cfg, buf, &self.critic)?;
        let actor = ActorFit {
            net: &mut self.actor,
            adam: &mut self.adam_actor,
            objective: Objective::clip(&adv),
        };
        let mut critic = [CriticFit {
            net: &mut self.critic,
            adam: &mut self.adam_critic,
            targets: &ret,
            metric: "loss/critic",
        }];
        let mut m = epochs::fit(&self.cfg, &mut self.rng, buf, Some(actor), &mut critic)?;
        rollout_metrics(buf, &ret, &mut m);
        self.rollout.clear();
        self.updates += 1;
        m.insert("updates", self.updates as f64);
        Ok(m)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        self.actor.save(dir.join(TASK_ACTOR))?;
        Ok(self.critic.save(dir.join(TASK_VALUE))?)
    }

    fn save_state(&self, dir: &Path) -> Result<()> {
        self.save(dir)?;
        let mut state = StateFile::new("ppo");
        self.adam_actor.write_state(&mut state, "adam_actor")?;
        self.adam_critic.write_state(&mut state, "adam_critic")?;
        self.rollout.write_state(&mut state)?;
        state.put_rng("rng", &self.rng)?;
        state.put("updates", &self.updates)?;
        state.save(dir.join(LEARNER_STATE))
    }

    fn load_state(&mut self, dir: &Path) -> Result<()> {
        let state = StateFile::load(dir.join(LEARNER_STATE), "ppo")?;
        self.actor.load_weights(dir.join(TASK_ACTOR))?;
        self.critic.load_weights(dir.join(TASK_VALUE))?;
        self.adam_actor
            .read_state(&state, "adam_actor", self.actor.store())?;
        self.adam_critic
            .read_state(&state, "adam_critic", self.critic.store())?;
        let dims = (self.actor.obs_dim(), self.actor.act_dim());
        self.rollout.read_state(&state, dims, 1)?;
        self.rng = state.rng("rng")?;
        self.updates = state.get("updates")?;
        Ok(())
    }
}

fn build(cfg: PpoConfig, ctx: &BuildContext) -> Result<Box<dyn Learner>> {
    cfg.validate("learner `ppo`")?;
    let spec = ctx.require_spec("learner `ppo`")?;
    match &ctx.artifacts {
        Some(_) => {
            let dir = require_artifacts(ctx, "learner `ppo`")?;
            let m = Manifest::load(&dir)?;
            m.check_dims(spec.obs_dim, spec.act_dim, "learner `ppo`")?;
            let actor = GaussianPolicy::load(dir.join(TASK_ACTOR))?;
            let critic = ValueNet::load(dir.join(TASK_VALUE))?;
            Ok(Box::new(PpoLearner::new(cfg, actor, critic, ctx.seed)))
        }
        None => Ok(Box::new(PpoLearner::from_scratch(
            cfg,
            spec.obs_dim,
            spec.act_dim,
            ctx.seed,
        )?)),
    }
}

farl_core::register_learner!(
    "ppo",
    "online PPO-clip with GAE, initialised from the offline actor and critic",
    PpoConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explained_variance_is_one_for_a_perfect_head_and_zero_for_the_mean() {
        let t = [1.0, 2.0, 3.0, 6.0];
        assert!((explained_variance(&t, &t) - 1.0).abs() < 1e-12);
        assert!(explained_variance(&[3.0; 4], &t).abs() < 1e-12);
        assert!(explained_variance(&[-3.0, 9.0, 0.0, 1.0], &t) < 0.0);
        assert!(explained_variance(&[0.0; 3], &[2.0; 3]).is_nan());
    }
    use crate::runner::{run_online, RunOptions};
    use crate::toy::reach_vec;
    use farl_core::ActMode;

    fn cfg() -> PpoConfig {
        PpoConfig {
            rollout_steps: 512,
            minibatch: 128,
            epochs: 4,
            clip: 0.2,
            lr_actor: 1e-3,
            lr_critic: 1e-3,
            reward_scale: 1.0,
            ..PpoConfig::default()
        }
    }

    #[test]
    fn ppo_improves_return_on_a_simple_task() {
        let mut venv = reach_vec(8, 1);
        let mut ppo = PpoLearner::from_scratch(cfg(), 2, 1, 3).unwrap();
        let opts = RunOptions {
            steps: 30_000,
            episodes: None,
            seed: 4,
            expert_return: None,
            stop: None,
            session: None,
        };
        let report = run_online(&mut venv, &mut ppo, None, &opts, |_, _| {}).unwrap();
        let eps = &report.episodes;
        let mean = |e: &[crate::runner::EpisodeRecord]| {
            e.iter().map(|x| x.ret).sum::<f32>() / e.len() as f32
        };
        let first = mean(&eps[..50]);
        let last = mean(&eps[eps.len() - 50..]);
        assert!(report.updates.len() >= 50, "{}", report.updates.len());
        assert!(
            last > first + 3.0,
            "return did not improve enough: first {first:.2}, last {last:.2}"
        );
    }

    #[test]
    fn updates_report_the_policys_std_and_the_value_heads_explained_variance() {
        let mut ppo = PpoLearner::from_scratch(cfg(), 2, 1, 3).unwrap();
        let opts = RunOptions {
            steps: 1024,
            episodes: None,
            seed: 4,
            expert_return: None,
            stop: None,
            session: None,
        };
        let report = run_online(&mut reach_vec(8, 1), &mut ppo, None, &opts, |_, _| {}).unwrap();
        let first = &report.updates[0].metrics;
        // The policy starts at log σ = −0.5; one update moves it a little.
        let std = first.get("policy/std").unwrap();
        assert!((std - (-0.5f64).exp()).abs() < 0.05, "{std}");
        assert!(first.get("value/explained_variance").unwrap() <= 1.0);
    }

    #[test]
    fn update_before_full_rollout_is_refused_and_checkpoint_round_trips() {
        let mut ppo = PpoLearner::from_scratch(cfg(), 2, 1, 3).unwrap();
        assert!(!ppo.ready());
        assert!(ppo.update().is_err());
        let dir = tempfile::tempdir().unwrap();
        ppo.save(dir.path()).unwrap();
        let actor = GaussianPolicy::load(dir.path().join(TASK_ACTOR)).unwrap();
        let critic = ValueNet::load(dir.path().join(TASK_VALUE)).unwrap();
        assert_eq!(actor.store().flat(), ppo.actor().store().flat());
        assert_eq!(critic.store().flat(), ppo.critic().store().flat());
    }

    /// Observes one two-env step, both envs shielded, rewards +1 / −1, until a rollout is full.
    fn fill_with_shielded_step(
        ppo: &mut PpoLearner,
        obs: &ndarray::Array2<f32>,
        executed: &ndarray::Array2<f32>,
        proposed: &ndarray::Array2<f32>,
        terminated: &[bool],
    ) {
        while !ppo.ready() {
            ppo.observe(&StepBatch {
                obs: obs.view(),
                actions: executed.view(),
                proposed: proposed.view(),
                rewards: &[1.0, -1.0],
                costs: &[0.0, 0.0],
                terminated,
                truncated: &[false, false],
                next_obs: obs.view(),
                shielded: &[true, true],
            })
            .unwrap();
        }
    }

    #[test]
    fn an_actor_that_skips_shielded_steps_does_not_move_on_a_fully_shielded_rollout() {
        let run = |shielded_steps: ShieldedSteps| {
            let cfg = PpoConfig {
                rollout_steps: 64,
                shielded_steps,
                ..cfg()
            };
            let mut ppo = PpoLearner::from_scratch(cfg, 2, 1, 3).unwrap();
            let (actor0, critic0) = (ppo.actor().store().flat(), ppo.critic().store().flat());
            let obs = ndarray::array![[0.5f32, -0.5], [-0.3, 0.2]];
            let actions = ndarray::array![[0.9f32], [-0.9]];
            fill_with_shielded_step(&mut ppo, &obs, &actions, &actions, &[false, true]);
            ppo.update().unwrap();
            (
                ppo.actor().store().flat() != actor0,
                ppo.critic().store().flat() != critic0,
            )
        };
        // (actor moved, critic moved) for each choice: the critic always learns.
        assert_eq!(run(ShieldedSteps::Skip), (false, true));
        assert_eq!(run(ShieldedSteps::Executed), (true, true));
        assert_eq!(run(ShieldedSteps::Proposed), (true, true));
    }

    #[test]
    fn an_actor_learning_proposals_moves_towards_the_proposal_that_paid_not_the_executed_action() {
        // Two envs, every step shielded and one step long: env 0 proposed +0.9, the shield
        // executed −0.9, and it paid +1; env 1 the mirror image, paying −1. Learning the
        // proposals raises the mean at env 0's state; learning the executed actions lowers it.
        let mean_change = |shielded_steps: ShieldedSteps| {
            let cfg = PpoConfig {
                rollout_steps: 64,
                shielded_steps,
                ..cfg()
            };
            let mut ppo = PpoLearner::from_scratch(cfg, 2, 1, 3).unwrap();
            let obs = ndarray::array![[0.5f32, -0.5], [-0.3, 0.2]];
            let executed = ndarray::array![[-0.9f32], [0.9]];
            let proposed = ndarray::array![[0.9f32], [-0.9]];
            let mean = |ppo: &PpoLearner| {
                let mut out = ndarray::Array2::<f32>::zeros((2, 1));
                let mut rng = rng_from_seed(0);
                ppo.policy()
                    .act_batch(obs.view(), ActMode::Mean, &mut rng, out.view_mut())
                    .unwrap();
                out[(0, 0)]
            };
            let before = mean(&ppo);
            fill_with_shielded_step(&mut ppo, &obs, &executed, &proposed, &[true, true]);
            ppo.update().unwrap();
            mean(&ppo) - before
        };
        let (proposals, executed) = (
            mean_change(ShieldedSteps::Proposed),
            mean_change(ShieldedSteps::Executed),
        );
        assert!(
            proposals > 0.0,
            "learning proposals moved the mean by {proposals}"
        );
        assert!(
            executed < 0.0,
            "learning executed actions moved the mean by {executed}"
        );
    }

    #[test]
    fn shielded_steps_is_one_config_key_and_the_old_flags_are_refused() {
        let c: PpoConfig = toml::from_str("shielded_steps = \"proposed\"").unwrap();
        assert_eq!(c.shielded_steps, ShieldedSteps::Proposed);
        for old in [
            "actor_skips_shielded = false",
            "actor_learns_proposed = true",
            "critic_skips_shielded = true",
        ] {
            let err = toml::from_str::<PpoConfig>(old).unwrap_err().to_string();
            let key = old.split(' ').next().unwrap();
            assert!(err.contains(key), "{err}");
        }
    }

    #[test]
    fn act_samples_what_the_policy_samples_with_the_same_rng() {
        let mut ppo = PpoLearner::from_scratch(cfg(), 2, 1, 3).unwrap();
        let obs = ndarray::array![[0.5f32, -0.5], [-0.3, 0.2], [0.1, 0.0]];
        let (mut a, mut b) = (
            ndarray::Array2::zeros((3, 1)),
            ndarray::Array2::zeros((3, 1)),
        );
        ppo.policy()
            .act_batch(
                obs.view(),
                ActMode::Sample,
                &mut rng_from_seed(7),
                a.view_mut(),
            )
            .unwrap();
        ppo.act(obs.view(), &mut rng_from_seed(7), b.view_mut())
            .unwrap();
        assert_eq!(a, b);
    }
}
