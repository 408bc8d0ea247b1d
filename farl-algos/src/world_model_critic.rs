//! The `world-model` safety critic (paper Eq. C_H, DESIGN §5.3): the failure-predicting latent
//! world model of farl-models rolled out H steps from (s, a), later actions from the current task
//! policy on decoded states, C_H = Σ_i γ_risk^i · C(z_i, a_i), batched over the VecEnv. With an
//! ensemble of world models (`farl pretrain`'s `wm_ensemble`) C_H is the members' mean.
//! ε_safe defaults to the value `farl pretrain` calibrated on held-out failure data.

use std::path::Path;

use farl_core::rng::derive_seed;
use farl_core::{BuildContext, Dataset, Error, FitOptions, Metrics, Policy, Result, SafetyCritic};
use farl_models::{ensemble_constraint_rollout_into, WorldModel, WorldModelConfig};
use ndarray::ArrayView2;
use serde::{Deserialize, Serialize};

use crate::artifacts::{load_world_models, world_model_member, Manifest};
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
    /// Ensemble members to use: `None` all that the pre-training has, `Some(n)` its first n (an
    /// ablation; ε_safe was calibrated for all of them, so set `threshold` too). Without
    /// pre-trained artifacts, how many `fit` trains (default 1).
    pub members: Option<usize>,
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

/// The world model (or an ensemble of them) behind the [`SafetyCritic`] trait.
pub struct WorldModelCritic {
    horizon: usize,
    gamma_risk: f32,
    epsilon: f32,
    models: Vec<WorldModel>,
    /// Members `fit` trains.
    fit_members: usize,
    model_cfg: Option<WorldModelConfig>,
    /// The second thread's copy of the task policy and the stamp it was copied at.
    helper_policy: Option<(u64, Box<dyn Policy>)>,
    /// The second thread's C_H.
    helper_out: Vec<f32>,
}

impl WorldModelCritic {
    /// Wraps a trained world model; unset options take the defaults.
    pub fn new(model: WorldModel, cfg: WorldModelCriticConfig, epsilon: f32) -> Self {
        Self::ensemble(vec![model], cfg, epsilon)
    }

    /// Wraps trained world models (the same data, other seeds): C_H is their mean.
    pub fn ensemble(models: Vec<WorldModel>, cfg: WorldModelCriticConfig, epsilon: f32) -> Self {
        Self {
            horizon: cfg.horizon.unwrap_or(DEFAULT_HORIZON),
            gamma_risk: cfg.gamma_risk.unwrap_or(DEFAULT_GAMMA_RISK),
            epsilon,
            fit_members: models.len().max(1),
            models,
            model_cfg: None,
            helper_policy: None,
            helper_out: Vec::new(),
        }
    }

    /// The first world model, once trained or loaded.
    pub fn model(&self) -> Option<&WorldModel> {
        self.models.first()
    }

    /// Every member (empty before `fit` or loading).
    pub fn models(&self) -> &[WorldModel] {
        &self.models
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
        if self.models.is_empty() {
            return Err(Error::Unsupported {
                component: "critic `world-model`".into(),
                operation: "rating actions before `fit` or loading pre-trained artifacts".into(),
            });
        }
        let (h, g) = (self.horizon, self.gamma_risk);
        let k = self.models.len();
        // An ensemble's second half runs on a second thread with its own copy of the task
        // policy, refreshed when the policy changes (after a PPO update): C_H is the shield's
        // per-step cost, and the second core is otherwise idle while envs are rolled out.
        let helper = match (k > 1, task_policy.stamp()) {
            (true, Some(stamp)) => {
                if self.helper_policy.as_ref().map(|(s, _)| *s) != Some(stamp) {
                    self.helper_policy = task_policy.boxed_clone().map(|p| (stamp, p));
                }
                self.helper_policy.as_mut().map(|(_, p)| p)
            }
            _ => None,
        };
        let Some(helper) = helper else {
            return Ok(ensemble_constraint_rollout_into(
                &self.models,
                obs,
                actions,
                task_policy,
                h,
                g,
                risk_out,
            )?);
        };
        let (near, far) = self.models.split_at_mut(k.div_ceil(2));
        let far_out = &mut self.helper_out;
        far_out.resize(risk_out.len(), 0.0);
        let (near_result, far_result) = std::thread::scope(|scope| {
            // Moved in as `&mut`: the members and the copy are `Send`, not `Sync`.
            let far_job = scope.spawn(move || {
                ensemble_constraint_rollout_into(far, obs, actions, &**helper, h, g, far_out)
            });
            let near_result =
                ensemble_constraint_rollout_into(near, obs, actions, task_policy, h, g, risk_out);
            (near_result, far_job.join())
        });
        near_result?;
        far_result.map_err(|_| Error::Unsupported {
            component: "critic `world-model`".into(),
            operation: "C_H on the second thread (it panicked)".into(),
        })??;
        let near_share = k.div_ceil(2) as f32 / k as f32;
        for (o, f) in risk_out.iter_mut().zip(&self.helper_out) {
            *o = near_share * *o + (1.0 - near_share) * f;
        }
        Ok(())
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
        let mut models = Vec::with_capacity(self.fit_members);
        let mut metrics = Metrics::new();
        for k in 0..self.fit_members {
            // Member 0 keeps the seed a one-model critic used.
            let seed = if k == 0 {
                options.seed
            } else {
                derive_seed(options.seed, k as u64)
            };
            let mut model = WorldModel::new(cfg.clone(), seed)?;
            let m = model.fit(data, options.steps, options.batch_size, seed)?;
            if k == 0 {
                metrics = m;
            } else {
                metrics.extend_prefixed(&format!("member{k}"), &m);
            }
            models.push(model);
        }
        self.models = models;
        Ok(metrics)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        if self.models.is_empty() {
            return Err(Error::Unsupported {
                component: "critic `world-model`".into(),
                operation: "saving before `fit` or loading pre-trained artifacts".into(),
            });
        }
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        for (k, m) in self.models.iter().enumerate() {
            m.save(dir.join(world_model_member(k)))?;
        }
        Ok(())
    }
}

fn build(cfg: WorldModelCriticConfig, ctx: &BuildContext) -> Result<Box<dyn SafetyCritic>> {
    if cfg.members == Some(0) {
        return Err(Error::Config {
            context: "critic `world-model`".into(),
            message: "members must be at least 1".into(),
        });
    }
    let (models, manifest) = match &ctx.artifacts {
        Some(dir) => {
            let manifest = Manifest::load(dir)?;
            if let Some(spec) = &ctx.env_spec {
                manifest.check_dims(spec.obs_dim, spec.act_dim, "critic `world-model`")?;
            }
            (
                load_world_models(dir, &manifest, cfg.members)?,
                Some(manifest),
            )
        }
        None => (Vec::new(), None),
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
    let model_cfg = match (models.is_empty(), &ctx.env_spec) {
        (true, Some(s)) => Some(WorldModelConfig::new(s.obs_dim, s.act_dim).horizon(horizon)),
        _ => None,
    };
    Ok(Box::new(WorldModelCritic {
        horizon,
        gamma_risk,
        epsilon,
        fit_members: cfg.members.unwrap_or(1),
        models,
        model_cfg,
        helper_policy: None,
        helper_out: Vec::new(),
    }))
}

farl_core::register_critic!(
    "world-model",
    "FARL's critic: C_H by H-step latent rollout of the failure-predicting world model (mean over its ensemble) with the task policy",
    WorldModelCriticConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::artifacts::{Manifest, WORLD_MODEL};
    use farl_core::registry::build_critic;
    use farl_core::{Env, ObsNormalizer};
    use farl_models::{GaussianPolicy, GaussianPolicyConfig};
    use ndarray::array;

    /// A toy-sized pre-training's manifest: ε_safe 0.2 calibrated at H 3, γ_risk 0.5.
    fn save_toy_manifest(dir: &Path, world_model_members: Option<usize>) {
        Manifest {
            task: "toy".into(),
            obs_dim: 2,
            act_dim: 1,
            normalizer: ObsNormalizer::identity(2),
            expert_return: None,
            epsilon_safe: Some(0.2),
            critic_horizon: Some(3),
            gamma_risk: Some(0.5),
            world_model_members,
        }
        .save(dir)
        .unwrap();
    }

    #[test]
    fn horizon_and_gamma_default_to_the_calibration_in_the_manifest() {
        let dir = tempfile::tempdir().unwrap();
        let wm = WorldModel::new(WorldModelConfig::new(2, 1).latent(16).hidden(32), 3).unwrap();
        wm.save(dir.path().join(WORLD_MODEL)).unwrap();
        save_toy_manifest(dir.path(), None);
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

    /// A scripted policy (no stamp, no copy): the ensemble stays on the calling thread.
    struct Push;
    impl Policy for Push {
        fn obs_dim(&self) -> usize {
            2
        }
        fn act_dim(&self) -> usize {
            1
        }
        fn act(
            &self,
            obs: &[f32],
            _: farl_core::ActMode,
            _: &mut dyn rand::RngCore,
            out: &mut [f32],
        ) -> Result<()> {
            out[0] = (0.5 - obs[0]).clamp(-1.0, 1.0);
            Ok(())
        }
    }

    #[test]
    fn an_ensemble_rates_the_mean_of_its_members_on_two_threads() {
        let members = || -> Vec<WorldModel> {
            (0..3)
                .map(|k| {
                    WorldModel::new(WorldModelConfig::new(2, 1).latent(16).hidden(32), 10 + k)
                        .unwrap()
                })
                .collect()
        };
        let cfg = WorldModelCriticConfig {
            horizon: Some(4),
            gamma_risk: Some(0.9),
            ..WorldModelCriticConfig::default()
        };
        let mut critic = WorldModelCritic::ensemble(members(), cfg, 0.1);
        let reference = members();
        let (obs, act) = (
            array![[0.3f32, -0.2], [1.0, 0.5], [-0.7, 0.1]],
            array![[0.4f32], [-0.9], [0.0]],
        );
        let mean_of_members = |policy: &dyn Policy| {
            let each: Vec<Vec<f32>> = reference
                .iter()
                .map(|m| {
                    let mut out = vec![0.0; 3];
                    ensemble_constraint_rollout_into(
                        std::slice::from_ref(m),
                        obs.view(),
                        act.view(),
                        policy,
                        4,
                        0.9,
                        &mut out,
                    )
                    .unwrap();
                    out
                })
                .collect();
            (0..3)
                .map(|r| each.iter().map(|e| e[r]).sum::<f32>() / 3.0)
                .collect::<Vec<f32>>()
        };
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        let mut out = vec![0.0; 3];
        // A network policy: the third member runs on the second thread with a copy of it.
        let mut policy = GaussianPolicy::new(GaussianPolicyConfig::new(2, 1), 4);
        critic
            .risk_batch(obs.view(), act.view(), &policy, &mut out)
            .unwrap();
        let before = mean_of_members(&policy);
        assert!(close(&out, &before), "{out:?} vs {before:?}");
        // The policy changes (a PPO update): the copy follows.
        let id = policy.store().ids().next().unwrap();
        let shifted: Vec<f32> = policy.store().values(id).iter().map(|v| v + 0.5).collect();
        policy.store_mut().set_values(id, &shifted).unwrap();
        critic
            .risk_batch(obs.view(), act.view(), &policy, &mut out)
            .unwrap();
        let after = mean_of_members(&policy);
        assert!(!close(&before, &after), "the change moves C_H");
        assert!(close(&out, &after), "{out:?} vs {after:?}");
        // A scripted policy cannot be copied: the same mean, on one thread.
        critic
            .risk_batch(obs.view(), act.view(), &Push, &mut out)
            .unwrap();
        let scripted = mean_of_members(&Push);
        assert!(close(&out, &scripted), "{out:?} vs {scripted:?}");
    }

    #[test]
    fn members_beyond_the_pretraining_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        for k in 0..2 {
            WorldModel::new(WorldModelConfig::new(2, 1).latent(16).hidden(32), k)
                .unwrap()
                .save(dir.path().join(world_model_member(k as usize)))
                .unwrap();
        }
        save_toy_manifest(dir.path(), Some(2));
        let ctx = BuildContext {
            seed: 0,
            env_spec: Some(crate::toy::Reach::new().spec().clone()),
            artifacts: Some(dir.path().to_path_buf()),
        };
        let build = |config: &str| {
            let table: toml::Table = toml::from_str(config).unwrap();
            build_critic("world-model", &table, &ctx).map(|_| ())
        };
        build("").unwrap();
        build("members = 1").unwrap();
        let e = build("members = 3").unwrap_err().to_string();
        assert!(
            e.contains("asked for 3 world-model members") && e.contains("has 2"),
            "{e}"
        );
        std::fs::remove_file(dir.path().join(world_model_member(1))).unwrap();
        let e = build("").unwrap_err().to_string();
        assert!(e.contains("world_model_1.ckpt"), "{e}");
    }
}
