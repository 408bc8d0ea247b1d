//! P3O, penalised proximal policy optimisation (Zhang et al. 2022): the PPO-clip
//! reward loss plus an exact ReLU penalty on the clipped cost surrogate,
//! L = L_clip^R + κ·ReLU(E[max(r·A_c, clip(r, 1±ε)·A_c)] + (J_c − d)), κ = 20.
//! Inside the budget (J_c < d, surrogate ≈ 0 near the old policy) the penalty and its gradient are
//! zero, so P3O is plain PPO there.

use dfdx::prelude::*;
use farl_core::{BuildContext, Learner, Metrics, Result};
use farl_models::nn::{Dev, Mat, Tp};
use serde::{Deserialize, Serialize};

use super::{Advantages, CostConfig, SafeRlAlgorithm, SafeRlCore, SafeRlLearner};
use crate::clip::{ActorBatch, Loss, RatioPenalty, RowWeights};
use crate::epochs::{gather, Objective};
use crate::ppo::PpoConfig;

/// `p3o` options.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct P3oConfig {
    /// PPO hyperparameters, as a `[learner.ppo]` table (default: [`PpoConfig::default`]).
    pub ppo: PpoConfig,
    /// Cost budget and cost critic, as a `[learner.cost]` table (default: [`CostConfig::default`]).
    pub cost: CostConfig,
    /// Penalty weight κ of the cost term (default 20).
    pub kappa: f32,
}

impl Default for P3oConfig {
    fn default() -> Self {
        Self {
            ppo: PpoConfig::default(),
            cost: CostConfig::default(),
            kappa: 20.0,
        }
    }
}

/// The differentiable penalty κ·ReLU(E_w[max(r·A_c, clip(r)·A_c)] + excess), excess = J_c − d,
/// the mean over the rows `weights` count.
pub fn penalty(
    ratio: Mat<Tp>,
    cost_adv: Mat,
    weights: &RowWeights,
    clip: f32,
    excess: f32,
    kappa: f32,
) -> Loss {
    // max(·) is the pessimistic bound for a cost (PPO's min for a reward).
    let surr1 = ratio.with_empty_tape() * cost_adv.clone();
    let surr2 = ratio.clamp(1.0 - clip, 1.0 + clip) * cost_adv;
    (weights.mean(surr1.maximum(surr2)) + excess).relu() * kappa
}

/// The same penalty on plain numbers (reports, tests).
pub fn penalty_value(ratios: &[f32], cost_adv: &[f32], clip: f32, excess: f32, kappa: f32) -> f32 {
    let n = ratios.len().max(1) as f32;
    let surr = ratios
        .iter()
        .zip(cost_adv)
        .map(|(&r, &a)| (r * a).max(r.clamp(1.0 - clip, 1.0 + clip) * a))
        .sum::<f32>()
        / n;
    kappa * (surr + excess).max(0.0)
}

/// P3O's update: PPO-clip on the reward advantages plus the cost penalty.
pub struct P3o {
    kappa: f32,
}

/// The `p3o` learner.
pub type P3oLearner = SafeRlLearner<P3o>;

impl P3oLearner {
    /// A learner around a built core, with penalty weight `kappa`.
    pub fn new(core: SafeRlCore, kappa: f32) -> Self {
        Self::from_parts(core, P3o { kappa })
    }
}

/// The penalty over the minibatches of one update, and the sum of its values.
struct CostPenalty<'a> {
    dev: Dev,
    cost_adv: &'a [f32],
    rows: Vec<f32>,
    clip: f32,
    excess: f32,
    kappa: f32,
    sum: f64,
    steps: usize,
}

impl RatioPenalty for CostPenalty<'_> {
    fn penalty(&mut self, ratio: Mat<Tp>, batch: &ActorBatch<'_>, weights: &RowWeights) -> Loss {
        gather(self.cost_adv, 1, batch.rows, &mut self.rows);
        let a = self
            .dev
            .tensor_from_vec(self.rows.clone(), (batch.rows.len(), 1));
        let p = penalty(ratio, a, weights, self.clip, self.excess, self.kappa);
        self.sum += p.array() as f64;
        self.steps += 1;
        p
    }
}

impl SafeRlAlgorithm for P3o {
    const NAME: &'static str = "p3o";

    fn update(&mut self, core: &mut SafeRlCore, adv: &Advantages) -> Result<Metrics> {
        let mut pen = CostPenalty {
            dev: core.actor.dev().clone(),
            cost_adv: &adv.cost,
            rows: Vec::new(),
            clip: core.ppo.clip,
            excess: adv.ep_cost - core.cost.cost_limit,
            kappa: self.kappa,
            sum: 0.0,
            steps: 0,
        };
        let objective = Objective {
            advantages: &adv.reward,
            penalty: Some(&mut pen),
        };
        let m = core.epochs(adv, Some(objective))?;
        let mean = pen.sum / pen.steps.max(1) as f64;
        Ok(m.with("p3o/penalty", mean))
    }
}

fn build(cfg: P3oConfig, ctx: &BuildContext) -> Result<Box<dyn Learner>> {
    farl_core::validate::Checker::new("learner `p3o`").non_negative("kappa", cfg.kappa)?;
    let core = SafeRlCore::from_context(cfg.ppo, cfg.cost, ctx, "learner `p3o`")?;
    Ok(Box::new(P3oLearner::new(core, cfg.kappa)))
}

farl_core::register_learner!(
    "p3o",
    "P3O: PPO-clip plus κ·ReLU(clipped cost surrogate + J_c − cost_limit), κ = 20",
    P3oConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runner::{run_online, RunOptions};
    use crate::toy::reach_vec;
    use farl_models::nn::ParamStore;

    /// Penalty value and its gradient w.r.t. the ratios.
    fn penalty_and_grad(ratios: &[f32], adv: &[f32], excess: f32) -> (f32, Vec<f32>) {
        let n = ratios.len();
        let mut store = ParamStore::new();
        let id = store.add("ratio", n, 1, ratios.to_vec());
        let a = store.dev().tensor_from_vec(adv.to_vec(), (n, 1));
        let w = RowWeights::all(store.dev(), n);
        let p = penalty(store.traced(id), a, &w, 0.2, excess, 20.0);
        let v = p.array();
        let mut g = p.backward();
        (v, store.grad(&mut g, id).to_vec())
    }

    #[test]
    fn penalty_is_zero_inside_the_budget_and_active_outside() {
        // At the old policy (ratio 1) with centred cost advantages the surrogate is 0.
        let ones = [1.0f32; 4];
        let adv = [0.5f32, -0.5, 1.0, -1.0];
        let (v, g) = penalty_and_grad(&ones, &adv, -0.3);
        assert_eq!(v, 0.0);
        assert!(g.iter().all(|&x| x == 0.0), "{g:?}");
        assert_eq!(penalty_value(&ones, &adv, 0.2, -0.3, 20.0), 0.0);
        // Over budget: κ·excess, and the gradient pushes ratios of costly actions down.
        let (v, g) = penalty_and_grad(&ones, &adv, 0.3);
        assert!((v - 6.0).abs() < 1e-5, "{v}");
        assert!(g[2] > 0.0 && g[3] < 0.0, "{g:?}");
        // Tape and plain forms agree off the old policy.
        let r = [1.3f32, 0.7, 1.1, 0.95];
        let (v, _) = penalty_and_grad(&r, &adv, 0.1);
        assert!((v - penalty_value(&r, &adv, 0.2, 0.1, 20.0)).abs() < 1e-5);
    }

    #[test]
    fn learner_reports_no_penalty_with_a_loose_budget_and_a_penalty_without() {
        let ppo = PpoConfig {
            rollout_steps: 256,
            minibatch: 256,
            epochs: 1,
            ..PpoConfig::default()
        };
        let run = |limit: f32| {
            let cost = CostConfig {
                cost_limit: limit,
                ..CostConfig::default()
            };
            let core = SafeRlCore::from_scratch(ppo.clone(), cost, 2, 1, 5).unwrap();
            let mut l = P3oLearner::new(core, 20.0);
            let opts = RunOptions {
                steps: 2048,
                episodes: None,
                seed: 1,
                expert_return: None,
                stop: None,
                session: None,
            };
            run_online(&mut reach_vec(8, 2), &mut l, None, &opts, |_, _| {}).unwrap()
        };
        let loose = run(100.0);
        assert!(loose.failure_episodes() > 0);
        for u in &loose.updates {
            assert_eq!(u.metrics.get("p3o/penalty"), Some(0.0));
        }
        let tight = run(0.0);
        let max_pen = tight
            .updates
            .iter()
            .map(|u| u.metrics.get("p3o/penalty").unwrap())
            .fold(0.0, f64::max);
        assert!(max_pen > 0.0, "no penalty despite failures");
    }
}
