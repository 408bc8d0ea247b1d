//! The `world-model` safety critic (paper Eq. C_H): the failure-predicting latent world model of
//! farl-models rolled out H steps from (s, a), later actions from the current task policy on
//! decoded states, C_H = Σ_i γ_risk^i · C(z_i, a_i), batched over the VecEnv. With an ensemble of
//! world models C_H is the members' mean. `fit` trains the members (in parallel, one per core)
//! on task and failure demos; ε_safe is the value `farl pretrain` calibrated on held-out
//! failure data.

use std::path::Path;

use farl_core::registry::PluginKind;
use farl_core::rng::{derive_seed, Stream};
use farl_core::{BuildContext, Dataset, Error, FitContext, Metrics, Policy, Result, SafetyCritic};
use farl_models::{ensemble_constraint_rollout_into, ConstraintLoss, WorldModel, WorldModelConfig};
use ndarray::{ArrayView2, Axis};
use serde::{Deserialize, Serialize};

use crate::artifacts::{load_world_models, world_model_member, Manifest};
use crate::critic_eval::{precedes_failure_labels, roc_auc};
use farl_models::checkpoint::Checkpoint;

/// Options of the `world-model` critic: how it rates actions online and how it trains.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldModelCriticConfig {
    /// ε_safe; `None` (the default) takes the value the pre-training calibrated, else
    /// [`DEFAULT_EPSILON_SAFE`].
    pub threshold: Option<f32>,
    /// Rollout horizon H of C_H, and the horizon the world model trains at (10). C_H grows with
    /// H: set `threshold` too when changing it online.
    pub horizon: usize,
    /// γ_risk of C_H (0.9).
    pub gamma_risk: f32,
    /// World models of the ensemble, trained on the same data with other seeds; C_H is their
    /// mean (1). Online, at most as many as were trained (fewer: the first of them).
    pub members: usize,
    /// Gradient steps of each world model (3000).
    pub steps: usize,
    /// Sequences per batch (128).
    pub batch: usize,
    /// Latent width (64).
    pub latent: usize,
    /// Hidden width (128).
    pub hidden: usize,
    /// Temporal weight λ of the H-step loss: step i weighs λ^i (0.5).
    pub rho: f32,
    /// How the constraint head is fitted: the paper's ‖σ(C) − c‖² (the default) or binary
    /// cross-entropy.
    pub constraint_loss: ConstraintLoss,
    /// `Some(τ)`: each world model ends as the Polyak average of its parameters over training;
    /// `None` (the default): the last iterate.
    pub param_ema: Option<f32>,
    /// Decoupled (AdamW) weight decay (0: Adam).
    pub weight_decay: f32,
    /// Fraction of the training sequences drawn to contain a failure (0.3).
    pub failure_fraction: f32,
    /// Weight c4 of the constraint loss (4).
    pub constraint_coef: f32,
}

impl Default for WorldModelCriticConfig {
    fn default() -> Self {
        Self {
            threshold: None,
            horizon: DEFAULT_HORIZON,
            gamma_risk: DEFAULT_GAMMA_RISK,
            members: 1,
            steps: 3000,
            batch: 128,
            latent: 64,
            hidden: 128,
            rho: 0.5,
            constraint_loss: ConstraintLoss::Mse,
            param_ema: None,
            weight_decay: 0.0,
            failure_fraction: 0.3,
            constraint_coef: 4.0,
        }
    }
}

impl WorldModelCriticConfig {
    /// The world model each member trains, for data of these sizes.
    pub fn model_config(
        &self,
        obs_dim: usize,
        act_dim: usize,
        normalizer: farl_core::ObsNormalizer,
    ) -> WorldModelConfig {
        let mut cfg = WorldModelConfig::new(obs_dim, act_dim)
            .latent(self.latent)
            .hidden(self.hidden)
            .horizon(self.horizon)
            .rho(self.rho)
            .constraint_loss(self.constraint_loss)
            .normalizer(normalizer);
        cfg.adam.weight_decay = self.weight_decay;
        cfg.param_ema = self.param_ema;
        cfg.failure_fraction = self.failure_fraction;
        cfg.constraint_coef = self.constraint_coef;
        cfg
    }

    /// Refuses values that would run wrong, naming the key and the range.
    pub fn validate(&self) -> Result<()> {
        use farl_core::validate::{Checker, MAX_COUNT, MAX_HORIZON, MAX_WIDTH};
        let c = Checker::new("critic `world-model`");
        c.optional(self.threshold, |t| c.non_negative("threshold", t))?;
        c.count("horizon", self.horizon, 1, MAX_HORIZON)?;
        c.in_half_open("gamma_risk", self.gamma_risk, 0.0, 1.0)?;
        c.count("members", self.members, 1, 64)?;
        c.count("steps", self.steps, 0, MAX_COUNT)?;
        c.count("batch", self.batch, 1, 1 << 20)?;
        c.count("latent", self.latent, 1, MAX_WIDTH)?;
        c.count("hidden", self.hidden, 1, MAX_WIDTH)?;
        c.in_half_open("rho", self.rho, 0.0, 1.0)?;
        c.optional(self.param_ema, |t| c.in_half_open("param_ema", t, 0.0, 1.0))?;
        c.non_negative("weight_decay", self.weight_decay)?;
        c.in_range("failure_fraction", self.failure_fraction, 0.0, 1.0)?;
        c.non_negative("constraint_coef", self.constraint_coef)
    }
}

/// ε_safe when neither the config nor a calibration gives one.
pub const DEFAULT_EPSILON_SAFE: f32 = 0.5;

/// C_H horizon H by default: at 80 Hz a 5-step alarm came too late for the recovery to stop a
/// puck already sliding out of bounded-push's boundary.
pub const DEFAULT_HORIZON: usize = 10;

/// γ_risk by default.
pub const DEFAULT_GAMMA_RISK: f32 = 0.9;

/// The world model (or an ensemble of them) behind the [`SafetyCritic`] trait.
pub struct WorldModelCritic {
    cfg: WorldModelCriticConfig,
    epsilon: f32,
    models: Vec<WorldModel>,
    /// The second thread's copy of the task policy and the stamp it was copied at.
    helper_policy: Option<(u64, Box<dyn Policy>)>,
}

impl WorldModelCritic {
    /// Wraps a trained world model.
    pub fn new(model: WorldModel, cfg: WorldModelCriticConfig, epsilon: f32) -> Self {
        Self::ensemble(vec![model], cfg, epsilon)
    }

    /// Wraps trained world models (the same data, other seeds): C_H is their mean.
    pub fn ensemble(models: Vec<WorldModel>, cfg: WorldModelCriticConfig, epsilon: f32) -> Self {
        Self {
            cfg,
            epsilon,
            models,
            helper_policy: None,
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

    /// Each member's held-out ROC-AUC alone, as metrics (ensembles only).
    fn member_aucs(
        &self,
        data: &Dataset,
        policy: &dyn Policy,
        log: &mut dyn FnMut(&str),
    ) -> Result<Metrics> {
        let mut metrics = Metrics::new();
        if self.models.len() < 2 || data.is_empty() {
            return Ok(metrics);
        }
        let labels = precedes_failure_labels(data, self.cfg.horizon);
        let mut scores = vec![0.0f32; data.len()];
        let mut aucs = Vec::new();
        for (k, wm) in self.models.iter().enumerate() {
            wm.constraint_rollout_into(
                data.obs(),
                data.actions(),
                policy,
                self.cfg.horizon,
                self.cfg.gamma_risk,
                &mut scores,
            )?;
            let auc = roc_auc(&scores, &labels).unwrap_or(f64::NAN);
            metrics.insert(format!("member{k}/heldout_roc_auc"), auc);
            aucs.push(format!("{auc:.3}"));
        }
        log(&format!(
            "  each world model alone: ROC-AUC {}",
            aucs.join(" / ")
        ));
        Ok(metrics)
    }
}

/// One world model to train: its member index and (initialisation, sampling) seeds.
#[derive(Clone, Copy, Debug)]
struct WorldModelJob {
    member: usize,
    seeds: (u64, u64),
}

impl WorldModelJob {
    /// Member `k`'s seeds under a pre-training seed; member 0 keeps a one-model critic's.
    fn of(member: usize, ctx_seed: u64) -> Self {
        let (init, sampling) = (
            Stream::WorldModelInit.of(ctx_seed),
            Stream::WorldModelSampling.of(ctx_seed),
        );
        let seeds = match member {
            0 => (init, sampling),
            k => (derive_seed(init, k as u64), derive_seed(sampling, k as u64)),
        };
        Self { member, seeds }
    }
}

/// Trains `jobs` on `data` at once, one thread each, returning each model with its metrics in
/// `jobs`' order. A member's training reads only its own seeds, so the models are those of
/// one-by-one training; in parallel an ensemble costs the wall-clock time of one model per core.
fn fit_world_models(
    jobs: &[WorldModelJob],
    cfg: &WorldModelConfig,
    data: &Dataset,
    steps: usize,
    batch: usize,
) -> Result<Vec<(WorldModel, Metrics)>> {
    let fit = |job: &WorldModelJob| -> Result<(WorldModel, Metrics)> {
        let mut wm = WorldModel::new(cfg.clone(), job.seeds.0)?;
        let m = wm.fit(data, steps, batch, job.seeds.1)?;
        Ok((wm, m))
    };
    let Some((first, rest)) = jobs.split_first() else {
        return Ok(Vec::new());
    };
    let results: Vec<Result<(WorldModel, Metrics)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = rest
            .iter()
            .map(|job| scope.spawn(move || fit(job)))
            .collect();
        let mut results = vec![fit(first)];
        for h in handles {
            results.push(h.join().unwrap_or_else(|_| {
                Err(Error::Unsupported {
                    component: "critic `world-model`".into(),
                    operation: "training a member (its thread panicked)".into(),
                })
            }));
        }
        results
    });
    results.into_iter().collect()
}

impl WorldModelCritic {
    /// Trains the members missing from `dir`, up to a core's worth at a time, saving each wave
    /// as it finishes (a killed pre-training resumes from the members it finished); loads the
    /// others.
    fn fit_members(&mut self, ctx: &mut FitContext<'_>) -> Result<Metrics> {
        let data = &ctx.data.critic_training;
        let model_cfg =
            self.cfg
                .model_config(data.obs_dim(), data.act_dim(), ctx.data.normalizer.clone());
        let mut slots: Vec<Option<WorldModel>> = Vec::with_capacity(self.cfg.members);
        let mut jobs = Vec::new();
        for k in 0..self.cfg.members {
            let file = world_model_member(k);
            if ctx.artifacts.join(&file).exists() {
                ctx.log(&format!("  reusing {file} in the output folder"));
                slots.push(Some(WorldModel::load(ctx.artifacts.join(&file))?));
            } else {
                jobs.push(WorldModelJob::of(k, ctx.seed));
                slots.push(None);
            }
        }
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        if self.cfg.members > 1 && !jobs.is_empty() {
            ctx.log(&format!(
                "  training {} of {} members, up to {} at a time",
                jobs.len(),
                self.cfg.members,
                threads.min(jobs.len())
            ));
        }
        let mut metrics = Metrics::new();
        for wave in jobs.chunks(threads) {
            let trained = fit_world_models(wave, &model_cfg, data, self.cfg.steps, self.cfg.batch)?;
            for (job, (wm, m)) in wave.iter().zip(trained) {
                let prefix = match job.member {
                    0 => "model".to_string(),
                    k => format!("member{k}"),
                };
                metrics.extend_prefixed(&prefix, &m);
                wm.save(ctx.artifacts.join(world_model_member(job.member)))?;
                slots[job.member] = Some(wm);
            }
        }
        self.models = slots.into_iter().flatten().collect();
        Ok(metrics)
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
        let (h, g) = (self.cfg.horizon, self.cfg.gamma_risk);
        let rows = obs.nrows();
        // The rows' second half runs on a second thread with its own copy of the task policy,
        // refreshed when the policy changes (after a PPO update): C_H is the shield's per-step
        // cost, and a row's C_H does not depend on the other rows (every product accumulates
        // each row on its own), so the split gives the same numbers as one thread.
        let helper = match (rows > 1, task_policy.stamp()) {
            (true, Some(stamp)) => {
                if self.helper_policy.as_ref().map(|(s, _)| *s) != Some(stamp) {
                    self.helper_policy = task_policy.boxed_clone().map(|p| (stamp, p));
                }
                self.helper_policy.as_mut().map(|(_, p)| p)
            }
            _ => None,
        };
        let models = &self.models[..];
        let Some(helper) = helper else {
            return Ok(ensemble_constraint_rollout_into(
                models,
                obs,
                actions,
                task_policy,
                h,
                g,
                risk_out,
            )?);
        };
        let split = rows / 2;
        let (near_obs, far_obs) = obs.split_at(Axis(0), split);
        let (near_act, far_act) = actions.split_at(Axis(0), split);
        let (near_out, far_out) = risk_out.split_at_mut(split);
        let (near_result, far_result) = std::thread::scope(|scope| {
            // Moved in as `&mut`: the policy copy is `Send`, not `Sync`.
            let far_job = scope.spawn(move || {
                ensemble_constraint_rollout_into(models, far_obs, far_act, &**helper, h, g, far_out)
            });
            let near_result = ensemble_constraint_rollout_into(
                models,
                near_obs,
                near_act,
                task_policy,
                h,
                g,
                near_out,
            );
            (near_result, far_job.join())
        });
        near_result?;
        far_result.map_err(|_| Error::Unsupported {
            component: "critic `world-model`".into(),
            operation: "C_H on the second thread (it panicked)".into(),
        })??;
        Ok(())
    }

    fn horizon(&self) -> Option<usize> {
        Some(self.cfg.horizon)
    }

    fn fit(&mut self, ctx: &mut FitContext<'_>) -> Result<Metrics> {
        let task_policy = ctx.require_task_policy("critic `world-model`")?;
        let line = format!(
            "world model: {} steps on {} transitions ({} episodes of failure data held out)",
            self.cfg.steps,
            ctx.data.critic_training.len(),
            ctx.data.failure_heldout.episodes().len()
        );
        ctx.log(&line);
        let mut metrics = self.fit_members(ctx)?;
        let members = self.member_aucs(&ctx.data.failure_heldout, task_policy, ctx.log)?;
        for (k, v) in members.iter() {
            metrics.insert(k, v);
        }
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
    cfg.validate()?;
    let models = match &ctx.artifacts {
        Some(dir) => {
            let manifest = Manifest::load(dir)?;
            if let Some(spec) = &ctx.env_spec {
                manifest.check_dims(spec.obs_dim, spec.act_dim, "critic `world-model`")?;
            }
            let trained: WorldModelCriticConfig = manifest
                .record(PluginKind::Critic, WORLD_MODEL_CRITIC)?
                .parse(PluginKind::Critic)?;
            if cfg.members > trained.members {
                return Err(Error::Config {
                    context: dir.display().to_string(),
                    message: format!(
                        "asked for {} world-model members; the pre-training has {}",
                        cfg.members, trained.members
                    ),
                });
            }
            load_world_models(dir, cfg.members)?
        }
        None => Vec::new(),
    };
    let epsilon = cfg.threshold.unwrap_or(DEFAULT_EPSILON_SAFE);
    Ok(Box::new(WorldModelCritic::ensemble(models, cfg, epsilon)))
}

/// Registry name of the world-model critic.
pub const WORLD_MODEL_CRITIC: &str = "world-model";

farl_core::register_critic!(
    WORLD_MODEL_CRITIC,
    "FARL's critic: C_H by H-step latent rollout of the failure-predicting world model (mean over its ensemble) with the task policy",
    WorldModelCriticConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::artifacts::{ComponentRecord, Manifest, WORLD_MODEL};
    use farl_core::registry::build_critic;
    use farl_core::{Env, ObsNormalizer};
    use farl_models::{GaussianPolicy, GaussianPolicyConfig};
    use ndarray::array;

    /// A toy-sized pre-training's manifest whose world-model record has `members` members,
    /// H 3 and γ_risk 0.5, calibrated at ε_safe 0.2.
    fn save_toy_manifest(dir: &Path, members: usize) -> ComponentRecord {
        let mut m = Manifest::new("toy", 2, 1, ObsNormalizer::identity(2), None);
        let cfg = WorldModelCriticConfig {
            horizon: 3,
            gamma_risk: 0.5,
            members,
            ..WorldModelCriticConfig::default()
        };
        let record = ComponentRecord {
            name: WORLD_MODEL_CRITIC.into(),
            config: farl_core::registry::config_to_table(PluginKind::Critic, "world-model", &cfg)
                .unwrap(),
            threshold: Some(0.2),
            metrics: Metrics::new(),
        };
        m.set_record(PluginKind::Critic, record.clone());
        m.complete = true;
        m.save(dir).unwrap();
        record
    }

    #[test]
    fn the_trained_horizon_and_gamma_hold_unless_an_experiment_overrides_them() {
        let dir = tempfile::tempdir().unwrap();
        let wm = WorldModel::new(WorldModelConfig::new(2, 1).latent(16).hidden(32), 3).unwrap();
        wm.save(dir.path().join(WORLD_MODEL)).unwrap();
        let record = save_toy_manifest(dir.path(), 1);
        let ctx = BuildContext {
            seed: 0,
            env_spec: Some(crate::toy::Reach::new().spec().clone()),
            artifacts: Some(dir.path().to_path_buf()),
        };
        let policy = GaussianPolicy::new(GaussianPolicyConfig::new(2, 1), 4);
        let (obs, act) = (array![[0.3f32, -0.2], [1.0, 0.5]], array![[0.4f32], [-0.9]]);
        let risk = |overrides: &str| {
            let table = record.merged(&toml::from_str(overrides).unwrap());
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
        assert_eq!(risk(""), (DEFAULT_EPSILON_SAFE, rollout(3, 0.5)));
        // Set in the experiment, they win over the record.
        assert_eq!(
            risk("horizon = 1\ngamma_risk = 0.9\nthreshold = 0.1"),
            (0.1, rollout(1, 0.9))
        );
        assert_ne!(rollout(1, 0.9), rollout(3, 0.5));
    }

    /// A scripted policy (no stamp, no copy): C_H stays on the calling thread.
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
    fn rows_split_over_two_threads_rate_as_the_whole_batch_on_one() {
        let members = |k: u64| -> Vec<WorldModel> {
            (0..k)
                .map(|k| {
                    WorldModel::new(WorldModelConfig::new(2, 1).latent(16).hidden(32), 10 + k)
                        .unwrap()
                })
                .collect()
        };
        let cfg = WorldModelCriticConfig {
            horizon: 4,
            gamma_risk: 0.9,
            ..WorldModelCriticConfig::default()
        };
        let obs = array![
            [0.3f32, -0.2],
            [1.0, 0.5],
            [-0.7, 0.1],
            [0.2, 0.9],
            [-1.0, -0.4]
        ];
        let act = array![[0.4f32], [-0.9], [0.0], [0.7], [-0.3]];
        for k in [1, 3] {
            let mut critic = WorldModelCritic::ensemble(members(k), cfg.clone(), 0.1);
            let reference = members(k);
            let one_thread = |policy: &dyn Policy| {
                let mut out = vec![0.0; 5];
                ensemble_constraint_rollout_into(
                    &reference,
                    obs.view(),
                    act.view(),
                    policy,
                    4,
                    0.9,
                    &mut out,
                )
                .unwrap();
                out
            };
            let mut out = vec![0.0; 5];
            // A network policy: the last three rows run on the second thread with a copy of it.
            let mut policy = GaussianPolicy::new(GaussianPolicyConfig::new(2, 1), 4);
            critic
                .risk_batch(obs.view(), act.view(), &policy, &mut out)
                .unwrap();
            assert!(critic.helper_policy.is_some(), "the split ran");
            let before = one_thread(&policy);
            assert_eq!(out, before, "{k} members");
            // The policy changes (a PPO update): the copy follows.
            let id = policy.store().ids().next().unwrap();
            let shifted: Vec<f32> = policy.store().values(id).iter().map(|v| v + 0.5).collect();
            policy.store_mut().set_values(id, &shifted).unwrap();
            critic
                .risk_batch(obs.view(), act.view(), &policy, &mut out)
                .unwrap();
            let after = one_thread(&policy);
            assert_ne!(before, after, "the change moves C_H");
            assert_eq!(out, after, "{k} members, changed policy");
            // A scripted policy cannot be copied: the same numbers, on one thread.
            critic
                .risk_batch(obs.view(), act.view(), &Push, &mut out)
                .unwrap();
            assert_eq!(out, one_thread(&Push), "{k} members, scripted policy");
        }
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
        let record = save_toy_manifest(dir.path(), 2);
        let ctx = BuildContext {
            seed: 0,
            env_spec: Some(crate::toy::Reach::new().spec().clone()),
            artifacts: Some(dir.path().to_path_buf()),
        };
        let build = |overrides: &str| {
            let table = record.merged(&toml::from_str(overrides).unwrap());
            build_critic("world-model", &table, &ctx).map(|_| ())
        };
        build("").unwrap();
        build("members = 1").unwrap();
        let e = build("members = 3").unwrap_err().to_string();
        assert!(
            e.contains("asked for 3 world-model members") && e.contains("has 2"),
            "{e}"
        );
        let e = build("members = 0").unwrap_err().to_string();
        assert!(e.contains("`members` must be in 1..=64, got 0"), "{e}");
        std::fs::remove_file(dir.path().join(world_model_member(1))).unwrap();
        let e = build("").unwrap_err().to_string();
        assert!(e.contains("world_model_1.ckpt"), "{e}");
    }

    #[test]
    fn world_models_trained_in_parallel_are_those_trained_one_by_one() {
        let data = crate::uni_o4::tests::reach_demos(6, 3);
        let cfg = WorldModelConfig::new(data.obs_dim(), data.act_dim())
            .latent(16)
            .hidden(32)
            .horizon(3)
            .normalizer(data.obs_normalizer());
        let jobs: Vec<WorldModelJob> = (0..3).map(|k| WorldModelJob::of(k, 7)).collect();
        let params = |models: &[(WorldModel, Metrics)]| -> Vec<Vec<f32>> {
            models
                .iter()
                .map(|(wm, _)| {
                    let s = wm.store();
                    s.ids().flat_map(|id| s.values(id)).collect()
                })
                .collect()
        };
        let one: Vec<_> = jobs
            .chunks(1)
            .flat_map(|job| fit_world_models(job, &cfg, &data, 20, 16).unwrap())
            .collect();
        let two = fit_world_models(&jobs, &cfg, &data, 20, 16).unwrap();
        let (p1, p2) = (params(&one), params(&two));
        assert_eq!(p1, p2, "training side by side changes no member");
        assert_ne!(p1[0], p1[1], "members differ by their seeds");
        let fresh = WorldModel::new(cfg.clone(), jobs[0].seeds.0).unwrap();
        let s = fresh.store();
        let untrained: Vec<f32> = s.ids().flat_map(|id| s.values(id)).collect();
        assert_ne!(p1[0], untrained, "they were trained");
        for ((_, m1), (_, m2)) in one.iter().zip(&two) {
            assert_eq!(m1, m2);
        }
    }
}
