//! The `learned` recovery policy: π_rec, pre-trained by Uni-O4 on recovery demos (paper §Offline
//! pre-training) and frozen online. It acts with its mean action: the shield wants the most
//! likely escape, not exploration.

use std::path::Path;

use farl_core::rng::Stream;
use farl_core::{BuildContext, Error, FitContext, Metrics, Policy, RecoveryPolicy, Result};
use farl_models::GaussianPolicy;
use ndarray::{ArrayView2, ArrayViewMut2};
use serde::{Deserialize, Serialize};

use crate::artifacts::{Manifest, RECOVERY_ACTOR};
use crate::uni_o4::{self, UniO4Config};
use farl_models::checkpoint::Checkpoint;

/// Options of the `learned` recovery.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnedRecoveryConfig {
    /// Offline training recipe on the recovery demos, as a `[recoveries.uni_o4]` table (default:
    /// [`UniO4Config::default`]).
    pub uni_o4: UniO4Config,
}

/// π_rec behind the [`RecoveryPolicy`] trait.
pub struct LearnedRecovery {
    cfg: LearnedRecoveryConfig,
    policy: Option<GaussianPolicy>,
}

impl LearnedRecovery {
    /// Wraps a trained policy.
    pub fn new(policy: GaussianPolicy) -> Self {
        Self {
            cfg: LearnedRecoveryConfig::default(),
            policy: Some(policy),
        }
    }

    /// The trained policy, if any.
    pub fn policy(&self) -> Option<&GaussianPolicy> {
        self.policy.as_ref()
    }

    fn trained(&self) -> Result<&GaussianPolicy> {
        self.policy.as_ref().ok_or_else(|| Error::Unsupported {
            component: "recovery `learned`".into(),
            operation: "acting before `fit` or loading pre-trained artifacts".into(),
        })
    }
}

impl RecoveryPolicy for LearnedRecovery {
    fn recover_batch(
        &mut self,
        obs: ArrayView2<'_, f32>,
        _task_policy: &dyn Policy,
        act_out: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        Ok(self.trained()?.mean_actions(obs, act_out)?)
    }

    fn fit(&mut self, ctx: &mut FitContext<'_>) -> Result<Metrics> {
        ctx.log("recovery policy: Uni-O4 on recovery demos");
        let seed = ctx.seed(Stream::RecoveryPolicy);
        let log = &mut *ctx.log;
        let out = uni_o4::train(
            &ctx.data.recovery,
            &ctx.data.normalizer,
            &self.cfg.uni_o4,
            seed,
            &mut |m| log(&format!("  recovery: {m}")),
        )?;
        self.policy = Some(out.policy);
        Ok(out.metrics)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        Ok(self.trained()?.save(dir.join(RECOVERY_ACTOR))?)
    }
}

fn build(cfg: LearnedRecoveryConfig, ctx: &BuildContext) -> Result<Box<dyn RecoveryPolicy>> {
    cfg.uni_o4.validate("recovery `learned` [uni_o4]")?;
    let policy = match &ctx.artifacts {
        Some(dir) => {
            if let Some(spec) = &ctx.env_spec {
                Manifest::load(dir)?.check_dims(
                    spec.obs_dim,
                    spec.act_dim,
                    "recovery `learned`",
                )?;
            }
            Some(GaussianPolicy::load(dir.join(RECOVERY_ACTOR))?)
        }
        None => None,
    };
    Ok(Box::new(LearnedRecovery { cfg, policy }))
}

farl_core::register_recovery!(
    "learned",
    "π_rec: Uni-O4 pre-trained on recovery demos, mean action, frozen online",
    LearnedRecoveryConfig,
    build
);
