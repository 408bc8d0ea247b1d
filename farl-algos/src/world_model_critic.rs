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
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldModelCriticConfig {
    /// ε_safe; `None` takes the calibrated value from the pre-trained manifest.
    pub threshold: Option<f32>,
    /// Rollout horizon H of C_H.
    pub horizon: usize,
    /// γ_risk.
    pub gamma_risk: f32,
}

impl Default for WorldModelCriticConfig {
    fn default() -> Self {
        Self {
            threshold: None,
            horizon: 5,
            gamma_risk: 0.9,
        }
    }
}

/// ε_safe when neither the config nor a manifest gives one.
pub const DEFAULT_EPSILON_SAFE: f32 = 0.5;

/// The world model behind the [`SafetyCritic`] trait.
pub struct WorldModelCritic {
    cfg: WorldModelCriticConfig,
    epsilon: f32,
    model: Option<WorldModel>,
    model_cfg: Option<WorldModelConfig>,
}

impl WorldModelCritic {
    /// Wraps a trained world model.
    pub fn new(model: WorldModel, cfg: WorldModelCriticConfig, epsilon: f32) -> Self {
        Self {
            cfg,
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
        let (h, g) = (self.cfg.horizon, self.cfg.gamma_risk);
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
                .horizon(self.cfg.horizon)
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
    let (model, calibrated, model_cfg) = match &ctx.artifacts {
        Some(dir) => {
            let manifest = Manifest::load(dir)?;
            if let Some(spec) = &ctx.env_spec {
                manifest.check_dims(spec.obs_dim, spec.act_dim, "critic `world-model`")?;
            }
            (
                Some(WorldModel::load(dir.join(WORLD_MODEL))?),
                manifest.epsilon_safe,
                None,
            )
        }
        None => {
            let model_cfg = ctx
                .env_spec
                .as_ref()
                .map(|s| WorldModelConfig::new(s.obs_dim, s.act_dim).horizon(cfg.horizon));
            (None, None, model_cfg)
        }
    };
    let epsilon = cfg.threshold.or(calibrated).unwrap_or(DEFAULT_EPSILON_SAFE);
    Ok(Box::new(WorldModelCritic {
        cfg,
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
