//! PPO-Lagrangian (Ray et al. 2019): PPO-clip on the combined advantage
//! (A_r − λ·A_c)/(1 + λ), with the multiplier λ ≥ 0 raised by Adam while the rollout's mean episode
//! cost J_c exceeds the budget d and lowered (down to 0) while it is under it.

use dfdx::prelude::*;
use farl_core::io::state_file::StateFile;
use farl_core::{BuildContext, Learner, Metrics, Result};
use farl_models::nn::{trace, Adam, AdamConfig, ParamId, ParamStore};
use serde::{Deserialize, Serialize};

use super::{Advantages, CostConfig, SafeRlAlgorithm, SafeRlCore, SafeRlLearner};
use crate::epochs::Objective;
use crate::ppo::PpoConfig;

/// `ppo-lag` options.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoLagConfig {
    /// PPO hyperparameters, as a `[learner.ppo]` table (default: [`PpoConfig::default`]).
    pub ppo: PpoConfig,
    /// Cost budget and cost critic, as a `[learner.cost]` table (default: [`CostConfig::default`]).
    pub cost: CostConfig,
    /// Adam learning rate of λ (default 0.035).
    pub lambda_lr: f32,
    /// λ at the start of fine-tuning (default 0).
    pub lambda_init: f32,
}

impl Default for PpoLagConfig {
    fn default() -> Self {
        Self {
            ppo: PpoConfig::default(),
            cost: CostConfig::default(),
            lambda_lr: 0.035,
            lambda_init: 0.0,
        }
    }
}

/// The Lagrange multiplier λ ≥ 0 with its own Adam: gradient ascent on λ·(J_c − d).
pub struct Lagrangian {
    store: ParamStore,
    id: ParamId,
    adam: Adam,
}

impl Lagrangian {
    /// λ = `init` (clamped to ≥ 0), optimised with Adam at `lr`.
    pub fn new(init: f32, lr: f32) -> Self {
        let mut store = ParamStore::new();
        let id = store.add("lambda", 1, 1, vec![init.max(0.0)]);
        Self {
            store,
            id,
            adam: Adam::new(AdamConfig::default().lr(lr)),
        }
    }

    /// Current λ.
    pub fn value(&self) -> f32 {
        self.store.values(self.id)[0]
    }

    /// One Adam step on the loss −λ·(J_c − d), then projection onto λ ≥ 0. Returns the new λ.
    pub fn update(&mut self, ep_cost: f32, cost_limit: f32) -> Result<f32> {
        let lam = trace(self.store.get(self.id).clone());
        let loss = (lam * -(ep_cost - cost_limit)).mean();
        let mut grads = loss.backward();
        self.adam.step(&mut self.store, &mut grads);
        let v = self.value();
        if v < 0.0 {
            self.store.set_values(self.id, &[0.0])?;
        }
        Ok(self.value())
    }

    /// Adds λ and its optimiser to a saved session's `state`.
    pub fn write_state(&self, state: &mut StateFile) -> farl_core::Result<()> {
        state.put_array("lambda", &self.store.values(self.id));
        self.adam.write_state(state, "adam_lambda")
    }

    /// Restores what [`Lagrangian::write_state`] wrote.
    pub fn read_state(&mut self, state: &StateFile) -> farl_core::Result<()> {
        let lambda = state.array("lambda", 1)?;
        if !(lambda[0].is_finite() && lambda[0] >= 0.0) {
            return Err(state.error(format!("λ = {} (must be finite and ≥ 0)", lambda[0])));
        }
        self.store.set_values(self.id, lambda)?;
        self.adam.read_state(state, "adam_lambda", &self.store)
    }
}

/// PPO-Lagrangian's update: λ from the rollout's J_c, then PPO-clip on the combined advantage.
pub struct PpoLag {
    lambda: Lagrangian,
}

/// The `ppo-lag` learner.
pub type PpoLagLearner = SafeRlLearner<PpoLag>;

impl PpoLagLearner {
    /// A learner around a built core.
    pub fn new(core: SafeRlCore, cfg: &PpoLagConfig) -> Self {
        let lambda = Lagrangian::new(cfg.lambda_init, cfg.lambda_lr);
        Self::from_parts(core, PpoLag { lambda })
    }

    /// Current λ.
    pub fn lambda(&self) -> f32 {
        self.algo.lambda.value()
    }
}

/// The advantage the actor's surrogate sees, (A_r − λ·A_c)/(1 + λ) per row: a costly action's
/// advantage falls with λ, and the division keeps its scale as λ grows.
pub fn combined_advantages(reward: &[f32], cost: &[f32], lambda: f32) -> Vec<f32> {
    reward
        .iter()
        .zip(cost)
        .map(|(r, c)| (r - lambda * c) / (1.0 + lambda))
        .collect()
}

impl SafeRlAlgorithm for PpoLag {
    const NAME: &'static str = "ppo-lag";

    fn update(&mut self, core: &mut SafeRlCore, adv: &Advantages) -> Result<Metrics> {
        // λ first, from this rollout's J_c, so the policy step already uses the updated penalty.
        let lam = self.lambda.update(adv.ep_cost, core.cost.cost_limit)?;
        let combined = combined_advantages(&adv.reward, &adv.cost, lam);
        let m = core.epochs(adv, Some(Objective::clip(&combined)))?;
        Ok(m.with("cost/lambda", lam as f64))
    }

    fn write_state(&self, state: &mut StateFile) -> Result<()> {
        self.lambda.write_state(state)
    }

    fn read_state(&mut self, state: &StateFile) -> Result<()> {
        self.lambda.read_state(state)
    }
}

fn build(cfg: PpoLagConfig, ctx: &BuildContext) -> Result<Box<dyn Learner>> {
    let c = farl_core::validate::Checker::new("learner `ppo-lag`");
    c.positive("lambda_lr", cfg.lambda_lr)?;
    c.non_negative("lambda_init", cfg.lambda_init)?;
    let core =
        SafeRlCore::from_context(cfg.ppo.clone(), cfg.cost.clone(), ctx, "learner `ppo-lag`")?;
    Ok(Box::new(PpoLagLearner::new(core, &cfg)))
}

farl_core::register_learner!(
    "ppo-lag",
    "PPO-Lagrangian: PPO-clip on (A_r − λA_c)/(1+λ), λ ≥ 0 by Adam on J_c − cost_limit",
    PpoLagConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runner::{run_online, RunOptions};
    use crate::toy::reach_vec;
    use farl_core::{ActMode, StepBatch};

    #[test]
    fn multiplier_rises_over_budget_and_returns_to_zero_under_it() {
        let mut l = Lagrangian::new(0.0, 0.035);
        let mut prev = l.value();
        for _ in 0..20 {
            let v = l.update(2.0, 0.5).unwrap();
            assert!(v > prev, "λ must rise while J_c > d: {prev} → {v}");
            prev = v;
        }
        assert!(prev > 0.3, "λ after 20 over-budget updates: {prev}");
        let mut hit_zero = false;
        for _ in 0..200 {
            let v = l.update(0.0, 0.5).unwrap();
            assert!(v >= 0.0);
            if v == 0.0 {
                hit_zero = true;
                break;
            }
        }
        assert!(
            hit_zero,
            "λ did not return to 0 under budget: {}",
            l.value()
        );
        // At the boundary of the feasible set it stays at 0.
        assert_eq!(l.update(0.0, 0.5).unwrap(), 0.0);
    }

    #[test]
    fn learner_raises_lambda_when_the_toy_task_fails() {
        let ppo = PpoConfig {
            rollout_steps: 256,
            minibatch: 128,
            epochs: 2,
            ..PpoConfig::default()
        };
        let cfg = PpoLagConfig {
            ppo: ppo.clone(),
            cost: CostConfig {
                cost_limit: 0.0,
                ..CostConfig::default()
            },
            lambda_lr: 0.05,
            lambda_init: 0.0,
        };
        // A wide random initial policy on the toy task leaves |x| > 1 in some episodes.
        let core = SafeRlCore::from_scratch(ppo, cfg.cost.clone(), 2, 1, 5).unwrap();
        let mut l = PpoLagLearner::new(core, &cfg);
        let mut venv = reach_vec(8, 2);
        let opts = RunOptions {
            steps: 2048,
            episodes: None,
            seed: 1,
            expert_return: None,
            stop: None,
            session: None,
        };
        let report = run_online(&mut venv, &mut l, None, &opts, |_, _| {}).unwrap();
        let fails = report.failure_episodes();
        let ups = &report.updates;
        assert_eq!(ups.len(), 8);
        let lam = ups.last().unwrap().metrics.get("cost/lambda").unwrap();
        let ep_cost: f64 = ups
            .iter()
            .map(|u| u.metrics.get("cost/ep_cost").unwrap())
            .sum();
        assert!(fails > 0 && ep_cost > 0.0, "toy task should fail sometimes");
        assert!(lam > 0.0, "λ stayed at {lam} with {fails} failure episodes");
        assert!(ups[0].metrics.get("loss/cost_critic").unwrap().is_finite());
    }

    #[test]
    fn with_a_fixed_multiplier_a_costly_actions_advantage_falls() {
        // The same reward advantage; the second action cost more than the first.
        let reward = [0.5f32, 0.5];
        let cost = [-0.25f32, 0.75];
        let lam = 0.5;
        assert_eq!(combined_advantages(&reward, &cost, 0.0), reward.to_vec());
        let with = combined_advantages(&reward, &cost, lam);
        assert!(
            with[1] < with[0],
            "costly action not ranked below: {with:?}"
        );
        // Below what λ's rescaling alone would leave it at.
        assert!(with[1] < reward[1] / (1.0 + lam), "{with:?}");
    }

    #[test]
    fn with_a_fixed_multiplier_the_actor_moves_away_from_the_costly_action() {
        // Two envs in the same state, every step a one-step episode with the same reward: env 0's
        // action +0.9 costs 1, env 1's −0.9 costs nothing, so only λ·A_c tells them apart.
        let ppo = PpoConfig {
            rollout_steps: 64,
            minibatch: 64,
            epochs: 4,
            lr_actor: 1e-3,
            ..PpoConfig::default()
        };
        let cfg = PpoLagConfig {
            ppo: ppo.clone(),
            cost: CostConfig::default(),
            lambda_lr: 0.0,
            lambda_init: 1.0,
        };
        let core = SafeRlCore::from_scratch(ppo, cfg.cost.clone(), 2, 1, 3).unwrap();
        let mut l = PpoLagLearner::new(core, &cfg);
        let obs = ndarray::array![[0.2f32, -0.1], [0.2, -0.1]];
        let actions = ndarray::array![[0.9f32], [-0.9]];
        let mean = |l: &PpoLagLearner| {
            let mut out = ndarray::Array2::zeros((2, 1));
            let mut rng = farl_core::rng::rng_from_seed(0);
            l.policy()
                .act_batch(obs.view(), ActMode::Mean, &mut rng, out.view_mut())
                .unwrap();
            out[(0, 0)]
        };
        let before = mean(&l);
        while !l.ready() {
            l.observe(&StepBatch {
                obs: obs.view(),
                actions: actions.view(),
                proposed: actions.view(),
                rewards: &[1.0, 1.0],
                costs: &[1.0, 0.0],
                terminated: &[true, true],
                truncated: &[false, false],
                next_obs: obs.view(),
                shielded: &[false, false],
            })
            .unwrap();
        }
        let m = l.update().unwrap();
        assert_eq!(m.get("cost/lambda"), Some(1.0));
        let after = mean(&l);
        assert!(
            after < before,
            "mean action {before} → {after}: towards the costly +0.9"
        );
    }
}
