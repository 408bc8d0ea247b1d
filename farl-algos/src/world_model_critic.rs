//! The `world-model` safety critic (paper Eq. C_H, DESIGN §5.3): the failure-predicting latent
//! world model of farl-models rolled out H steps from (s, a), later actions from the current task
//! policy on decoded states, C_H = Σ_i γ_risk^i · C(z_i, a_i), batched over the VecEnv.
//! ε_safe defaults to the value `farl pretrain` calibrated on held-out failure data.

use std::path::Path;

use farl_core::{BuildContext, Dataset, Error, FitOptions, Metrics, Policy, Result, SafetyCritic};
use farl_models::{WorldModel, WorldModelConfig};
use ndarray::ArrayView2;
use serde::{Deserialize, Serialize};

use crate::artifacts::{Manifest, WORLD_MODEL};
use farl_models::checkpoint::Checkpoint;

/// Options of the `world-model` critic.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldModelCriticConfig {
    /// ε_safe; `None` takes the calibrated value from the pre-trained manifest.
    pub threshold: Option<f32>,
    /// Rollout horizon H of C_H; `None` takes the one ε_safe was calibrated at (manifest), else
    /// [`DEFAULT_HORIZON`]. Set it together with `threshold`: C_H grows with H.
    pub horizon: Option<usize>,
    /// γ_risk; `None` as for `horizon` ([`DEFAULT_GAMMA_RISK`]).
    pub gamma_risk: Option<f32>,
}

/// ε_safe when neither the config nor a manifest gives one.
pub const DEFAULT_EPSILON_SAFE: f32 = 0.5;

/// C_H horizon H when neither the config nor a manifest gives one, and `farl pretrain`'s
/// default. DESIGN §5.3 says 5 (62 ms at 80 Hz); on bounded-push a 5-step alarm came 4–11 steps
/// before the puck left, too late for the recovery to stop a puck already sliding out. 200k-step
/// `farl` fine-tuning, 3 seeds, failure episodes (uni-o4 264): H 5 149, H 10 133; with a
/// 10-step hold (`farl_core::ShieldConfig`) H 5 136, **H 10 89**, training return unchanged
/// (83.2–83.5). H 15 was worse than 10 in the shield probe (its model's held-out AUC 0.90).
pub const DEFAULT_HORIZON: usize = 10;

/// γ_risk when neither the config nor a manifest gives one (DESIGN §5.3).
pub const DEFAULT_GAMMA_RISK: f32 = 0.9;

/// The world model behind the [`SafetyCritic`] trait.
pub struct WorldModelCritic {
    horizon: usize,
    gamma_risk: f32,
    epsilon: f32,
    model: Option<WorldModel>,
    model_cfg: Option<WorldModelConfig>,
}

impl WorldModelCritic {
    /// Wraps a trained world model; unset options take the defaults.
    pub fn new(model: WorldModel, cfg: WorldModelCriticConfig, epsilon: f32) -> Self {
        Self {
            horizon: cfg.horizon.unwrap_or(DEFAULT_HORIZON),
            gamma_risk: cfg.gamma_risk.unwrap_or(DEFAULT_GAMMA_RISK),
            epsilon,
            model: Some(model),
            model_cfg: None,
        }
    }

    /// The world model, once trained or loaded.
    pub fn model(&self) -> Option<&WorldModel> {
        self.model.as_ref()
    }

    fn trained(&self) -> Result<&WorldModel> {
        self.model.as_ref().ok_or_else(|| Error::Unsupported {
            component: "critic `world-model`".into(),
            operation: "rating actions before `fit` or loading pre-trained artifacts".into(),
        })
    }
}

impl SafetyCritic for WorldModelCritic {
    fn threshold(&self) -> f32 {
        self.epsilon
    }

    fn set_threshold(&mut self, epsilon_safe: f32) {
        self.epsilon = epsilon_safe;
    }

    fn risk_batch(
        &mut self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
        task_policy: &dyn Policy,
        risk_out: &mut [f32],
    ) -> Result<()> {
        let (h, g) = (self.horizon, self.gamma_risk);
        Ok(self
            .trained()?
            .constraint_rollout_into(obs, actions, task_policy, h, g, risk_out)?)
    }

    fn fit(
        &mut self,
        data: &Dataset,
        _task_policy: &dyn Policy,
        options: &FitOptions,
    ) -> Result<Metrics> {
        let cfg = self.model_cfg.clone().unwrap_or_else(|| {
            WorldModelConfig::new(data.obs_dim(), data.act_dim())
                .horizon(self.horizon)
                .normalizer(data.obs_normalizer())
        });
        let mut model = WorldModel::new(cfg, options.seed)?;
        let m = model.fit(data, options.steps, options.batch_size, options.seed)?;
        self.model = Some(model);
        Ok(m)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        Ok(self.trained()?.save(dir.join(WORLD_MODEL))?)
    }
}

fn build(cfg: WorldModelCriticConfig, ctx: &BuildContext) -> Result<Box<dyn SafetyCritic>> {
    let (model, manifest) = match &ctx.artifacts {
        Some(dir) => {
            let manifest = Manifest::load(dir)?;
            if let Some(spec) = &ctx.env_spec {
                manifest.check_dims(spec.obs_dim, spec.act_dim, "critic `world-model`")?;
            }
            (
                Some(WorldModel::load(dir.join(WORLD_MODEL))?),
                Some(manifest),
            )
        }
        None => (None, None),
    };
    let m = manifest.as_ref();
    let horizon = cfg
        .horizon
        .or(m.and_then(|m| m.critic_horizon))
        .unwrap_or(DEFAULT_HORIZON);
    let gamma_risk = cfg
        .gamma_risk
        .or(m.and_then(|m| m.gamma_risk))
        .unwrap_or(DEFAULT_GAMMA_RISK);
    let epsilon = cfg
        .threshold
        .or(m.and_then(|m| m.epsilon_safe))
        .unwrap_or(DEFAULT_EPSILON_SAFE);
    let model_cfg = match (&model, &ctx.env_spec) {
        (None, Some(s)) => Some(WorldModelConfig::new(s.obs_dim, s.act_dim).horizon(horizon)),
        _ => None,
    };
    Ok(Box::new(WorldModelCritic {
        horizon,
        gamma_risk,
        epsilon,
        model,
        model_cfg,
    }))
}

farl_core::register_critic!(
    "world-model",
    "FARL's critic: C_H by H-step latent rollout of the failure-predicting world model with the task policy",
    WorldModelCriticConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::artifacts::Manifest;
    use farl_core::registry::build_critic;
    use farl_core::{Env, ObsNormalizer};
    use farl_models::{GaussianPolicy, GaussianPolicyConfig};
    use ndarray::array;

    #[test]
    fn horizon_and_gamma_default_to_the_calibration_in_the_manifest() {
        let dir = tempfile::tempdir().unwrap();
        let wm = WorldModel::new(WorldModelConfig::new(2, 1).latent(16).hidden(32), 3).unwrap();
        wm.save(dir.path().join(WORLD_MODEL)).unwrap();
        Manifest {
            task: "toy".into(),
            obs_dim: 2,
            act_dim: 1,
            normalizer: ObsNormalizer::identity(2),
            expert_return: None,
            epsilon_safe: Some(0.2),
            critic_horizon: Some(3),
            gamma_risk: Some(0.5),
        }
        .save(dir.path())
        .unwrap();
        let ctx = BuildContext {
            seed: 0,
            env_spec: Some(crate::toy::Reach::new().spec().clone()),
            artifacts: Some(dir.path().to_path_buf()),
        };
        let policy = GaussianPolicy::new(GaussianPolicyConfig::new(2, 1), 4);
        let (obs, act) = (array![[0.3f32, -0.2], [1.0, 0.5]], array![[0.4f32], [-0.9]]);
        let risk = |config: &str| {
            let table: toml::Table = toml::from_str(config).unwrap();
            let mut critic = build_critic("world-model", &table, &ctx).unwrap();
            let mut out = vec![0.0; 2];
            critic
                .risk_batch(obs.view(), act.view(), &policy, &mut out)
                .unwrap();
            (critic.threshold(), out)
        };
        let model = WorldModel::load(dir.path().join(WORLD_MODEL)).unwrap();
        let rollout = |h, g| {
            model
                .constraint_rollout(obs.view(), act.view(), &policy, h, g)
                .unwrap()
        };
        assert_eq!(risk(""), (0.2, rollout(3, 0.5)));
        // Set in the config, they win over the manifest.
        assert_eq!(
            risk("horizon = 1\ngamma_risk = 0.9\nthreshold = 0.1"),
            (0.1, rollout(1, 0.9))
        );
        assert_ne!(rollout(1, 0.9), rollout(3, 0.5));
    }
}
