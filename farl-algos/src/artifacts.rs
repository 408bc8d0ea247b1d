//! The folder `farl pretrain` writes and the online plugins (`ppo`, `learned`, `world-model`) load
//! from via `BuildContext::artifacts`: a `manifest.json` (task, sizes, the offline observation
//! statistics, the expert reference return) next to one checkpoint per network.

use std::path::{Path, PathBuf};

use farl_core::io::write_atomic;
use farl_core::{BuildContext, Error, ObsNormalizer, Result};
use serde::{Deserialize, Serialize};

/// Manifest file name.
pub const MANIFEST: &str = "manifest.json";
/// Task policy (Uni-O4 hand-over member).
pub const TASK_ACTOR: &str = "task_actor.ckpt";
/// Every Uni-O4 member of the task policy, the handed-over one included, so that another
/// hand-over rule can be tried without re-training: `task_member<m>_actor.ckpt`.
pub fn task_member_actor(member: usize) -> String {
    format!("task_member{member}_actor.ckpt")
}
/// State-value net V(s) of the task policy (initialises PPO's critic).
pub const TASK_VALUE: &str = "task_value.ckpt";
/// Recovery policy π_rec.
pub const RECOVERY_ACTOR: &str = "recovery_actor.ckpt";
/// World model (the FARL safety critic); member 0 of its ensemble.
pub const WORLD_MODEL: &str = "world_model.ckpt";

/// Checkpoint of world-model ensemble member `k`: [`WORLD_MODEL`] for 0 (what a one-model folder
/// and MPPI read), `world_model_<k>.ckpt` after it.
pub fn world_model_member(k: usize) -> String {
    if k == 0 {
        WORLD_MODEL.to_string()
    } else {
        format!("world_model_{k}.ckpt")
    }
}

/// What every pre-trained component shares.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Task the artifacts were trained for.
    pub task: String,
    /// Observation length.
    pub obs_dim: usize,
    /// Action length.
    pub act_dim: usize,
    /// Observation statistics of the offline data; every network consumes normalised inputs.
    pub normalizer: ObsNormalizer,
    /// Mean return of the scripted expert (normalised return 100), when known.
    pub expert_return: Option<f32>,
    /// ε_safe of the world-model critic calibrated on held-out failure data, when trained.
    #[serde(default)]
    pub epsilon_safe: Option<f32>,
    /// The horizon H that the world model was trained at and ε_safe calibrated for: C_H
    /// over another horizon is on another scale, so the critic and MPPI default to it.
    /// Manifests written before it was recorded were calibrated at 5, the default then.
    #[serde(default = "horizon_before_it_was_recorded")]
    pub critic_horizon: Option<usize>,
    /// γ_risk of that calibration.
    #[serde(default)]
    pub gamma_risk: Option<f32>,
    /// World models whose mean C_H ε_safe was calibrated on ([`world_model_member`]); `None`
    /// (manifests from before ensembles) is one.
    #[serde(default)]
    pub world_model_members: Option<usize>,
}

fn horizon_before_it_was_recorded() -> Option<usize> {
    Some(5)
}

/// Writes `value` as pretty JSON to `path` atomically (temp file + rename).
pub(crate) fn save_json<T: Serialize>(value: &T, path: &Path) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("artifact records serialise");
    write_atomic(path, text.as_bytes())
}

/// Reads a JSON record; a malformed one is an error naming the file.
pub(crate) fn load_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Config {
        context: path.display().to_string(),
        message: e.to_string(),
    })
}

impl Manifest {
    /// Writes `dir/manifest.json` atomically.
    pub fn save(&self, dir: &Path) -> Result<()> {
        save_json(self, &dir.join(MANIFEST))
    }

    /// Reads `dir/manifest.json`.
    pub fn load(dir: &Path) -> Result<Self> {
        load_json(&dir.join(MANIFEST))
    }

    /// Refuses artifacts trained for a task of other sizes.
    pub fn check_dims(&self, obs_dim: usize, act_dim: usize, component: &str) -> Result<()> {
        if (self.obs_dim, self.act_dim) != (obs_dim, act_dim) {
            return Err(Error::Config {
                context: component.to_string(),
                message: format!(
                    "pre-trained artifacts are for `{}` ({}-D obs, {}-D actions), the env has {}-D obs, {}-D actions",
                    self.task, self.obs_dim, self.act_dim, obs_dim, act_dim
                ),
            });
        }
        Ok(())
    }
}

/// The world-model ensemble of `dir`: its manifest's members, or the first `limit` of them (an
/// ablation; more than it has is an error naming both counts).
pub fn load_world_models(
    dir: &Path,
    manifest: &Manifest,
    limit: Option<usize>,
) -> Result<Vec<farl_models::WorldModel>> {
    use farl_models::checkpoint::Checkpoint;
    let have = manifest.world_model_members.unwrap_or(1);
    let n = limit.unwrap_or(have);
    if n == 0 || n > have {
        return Err(Error::Config {
            context: dir.display().to_string(),
            message: format!(
                "asked for {n} world-model members; the pre-training has {have} (at least 1)"
            ),
        });
    }
    (0..n)
        .map(|k| {
            Ok(farl_models::WorldModel::load(
                dir.join(world_model_member(k)),
            )?)
        })
        .collect()
}

/// The pre-trained task policy of `dir`, checked against the task it is meant for.
pub fn load_task_policy(dir: &Path, task: &str) -> Result<farl_models::GaussianPolicy> {
    let m = Manifest::load(dir)?;
    if m.task != task {
        return Err(Error::Config {
            context: dir.display().to_string(),
            message: format!("artifacts were pre-trained for `{}`, not `{task}`", m.task),
        });
    }
    use farl_models::checkpoint::Checkpoint;
    Ok(farl_models::GaussianPolicy::load(dir.join(TASK_ACTOR))?)
}

/// The artifacts folder of a build context, or an error naming the component that needs it.
pub fn require_artifacts(ctx: &BuildContext, component: &str) -> Result<PathBuf> {
    ctx.artifacts.clone().ok_or_else(|| Error::Config {
        context: component.to_string(),
        message: "needs pre-trained artifacts (BuildContext::artifacts, `--pretrained DIR`)".into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manifest_round_trips_and_checks_dims() {
        let dir = tempfile::tempdir().unwrap();
        let m = Manifest {
            task: "t".into(),
            obs_dim: 2,
            act_dim: 1,
            normalizer: ObsNormalizer::identity(2),
            expert_return: Some(10.0),
            epsilon_safe: Some(0.4),
            critic_horizon: Some(10),
            gamma_risk: Some(0.9),
            world_model_members: Some(2),
        };
        m.save(dir.path()).unwrap();
        assert_eq!(Manifest::load(dir.path()).unwrap(), m);
        // A manifest from before the horizon was recorded was calibrated at H = 5.
        let text = std::fs::read_to_string(dir.path().join(MANIFEST)).unwrap();
        let mut old: serde_json::Value = serde_json::from_str(&text).unwrap();
        old.as_object_mut().unwrap().remove("critic_horizon");
        std::fs::write(dir.path().join(MANIFEST), old.to_string()).unwrap();
        assert_eq!(Manifest::load(dir.path()).unwrap().critic_horizon, Some(5));
        let err = m.check_dims(39, 4, "ppo").unwrap_err().to_string();
        assert!(err.contains("39-D obs"), "{err}");
        let err = Manifest::load(&dir.path().join("nope"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("manifest.json"), "{err}");
    }
}
