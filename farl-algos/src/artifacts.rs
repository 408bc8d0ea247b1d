//! The folder `farl pretrain` writes and the online plugins (`ppo`, `learned`, `world-model`) load
//! from via `BuildContext::artifacts`: a `manifest.json` (task, sizes, the offline observation
//! statistics, the expert reference return, and one record per trained component with its
//! config and calibrated threshold) next to one checkpoint per network.

use std::path::{Path, PathBuf};

use farl_core::io::write_atomic;
use farl_core::registry::{parse_config, PluginConfig, PluginKind};
use farl_core::{BuildContext, Error, Metrics, ObsNormalizer, Result};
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
/// An online learner's training state beside its networks (optimiser moments, the partial
/// rollout, its random stream: [`farl_core::io::state_file`]), in a saved session.
pub const LEARNER_STATE: &str = "learner.state";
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

/// Version of the manifest format; a reader refuses manifests of another version.
pub const MANIFEST_FORMAT: u32 = 2;

/// One trained component of a pre-training: what it is, how it was configured, and what its
/// calibration and training produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComponentRecord {
    /// Registry name.
    pub name: String,
    /// Its whole config as trained, every default filled in
    /// (`farl_core::registry::resolve_config`).
    pub config: PluginConfig,
    /// ε_safe calibrated for it on held-out failure data (critics only).
    #[serde(default)]
    pub threshold: Option<f32>,
    /// What its training reported.
    #[serde(default)]
    pub metrics: Metrics,
}

impl ComponentRecord {
    /// The record's config parsed as its plugin's typed config.
    pub fn parse<T: serde::de::DeserializeOwned>(&self, kind: PluginKind) -> Result<T> {
        parse_config(kind, &self.name, &self.config)
    }

    /// The config a run builds the component with: the trained config, with the keys an
    /// experiment's section sets (other than `name`) taking their place.
    pub fn merged(&self, overrides: &PluginConfig) -> PluginConfig {
        let mut out = self.config.clone();
        for (k, v) in overrides.iter().filter(|(k, _)| k.as_str() != "name") {
            out.insert(k.clone(), v.clone());
        }
        out
    }
}

/// What every pre-trained component shares, and one record per trained component.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`MANIFEST_FORMAT`].
    pub format: u32,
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
    /// The offline learner of the task policy.
    #[serde(default)]
    pub task_policy: Option<ComponentRecord>,
    /// Trained safety critics, in training order.
    #[serde(default)]
    pub critics: Vec<ComponentRecord>,
    /// Trained recovery policies, in training order.
    #[serde(default)]
    pub recoveries: Vec<ComponentRecord>,
    /// Every stage finished; a killed pre-training leaves it `false` (run it again to resume).
    #[serde(default)]
    pub complete: bool,
    /// The FailureBench version of the task and data it was trained on
    /// ([`farl_envs::FAILUREBENCH_VERSION`], set by [`Manifest::new`] for a FailureBench task;
    /// `None` for other envs, and in manifests written before versions, which count as version
    /// 1). [`Manifest::load`] refuses another version of a FailureBench task. Left out of the
    /// JSON when `None`, so the seal of a manifest written before the field still holds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub benchmark_version: Option<u32>,
    /// CRC-32 of the manifest's contents (computed with this field 0), so an edited or
    /// corrupted manifest is refused rather than trusted.
    #[serde(default)]
    pub checksum: u32,
}

pub use farl_core::validate::MAX_DIM;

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
    /// A manifest with no components yet, of the current FailureBench version where `task` is a
    /// FailureBench task.
    pub fn new(
        task: &str,
        obs_dim: usize,
        act_dim: usize,
        normalizer: ObsNormalizer,
        expert_return: Option<f32>,
    ) -> Self {
        Self {
            format: MANIFEST_FORMAT,
            task: task.to_string(),
            obs_dim,
            act_dim,
            normalizer,
            expert_return,
            task_policy: None,
            critics: Vec::new(),
            recoveries: Vec::new(),
            complete: false,
            benchmark_version: farl_envs::version::version_for(task),
            checksum: 0,
        }
    }

    /// CRC-32 of the contents: the compact JSON of the manifest with `checksum` 0.
    fn contents_checksum(&self) -> u32 {
        let unsealed = Manifest {
            checksum: 0,
            ..self.clone()
        };
        let bytes = serde_json::to_vec(&unsealed).expect("a manifest serialises");
        crc32fast::hash(&bytes)
    }

    /// Writes `dir/manifest.json` atomically, sealed with its checksum.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let mut sealed = self.clone();
        sealed.checksum = self.contents_checksum();
        save_json(&sealed, &dir.join(MANIFEST))
    }

    /// Refuses a manifest whose values cannot be right: sizes out of range, observation
    /// statistics of another length or not finite, thresholds that are not finite numbers.
    pub fn validate(&self, origin: &str) -> Result<()> {
        let c = farl_core::validate::Checker::new(origin);
        c.count("obs_dim", self.obs_dim, 1, MAX_DIM)?;
        c.count("act_dim", self.act_dim, 1, MAX_DIM)?;
        let n = &self.normalizer;
        if n.mean.len() != self.obs_dim || n.std.len() != self.obs_dim {
            return Err(c.error(
                "normalizer",
                format_args!(
                    "has {} means and {} stds for {}-D observations",
                    n.mean.len(),
                    n.std.len(),
                    self.obs_dim
                ),
            ));
        }
        if n.mean.iter().chain(&n.std).any(|v| !v.is_finite()) || n.std.iter().any(|&s| s <= 0.0) {
            return Err(c.error("normalizer", "must hold finite means and positive stds"));
        }
        c.optional(self.expert_return, |r| c.finite("expert_return", r))?;
        for r in self.critics.iter().chain(&self.recoveries) {
            c.optional(r.threshold, |t| {
                c.finite(&format!("{}.threshold", r.name), t)
            })?;
        }
        Ok(())
    }

    /// Reads `dir/manifest.json`; one of another format, or of another FailureBench version
    /// ([`farl_core::Error::BenchmarkVersion`]), is an error that says so.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        Self::from_json(&text, &path)
    }

    /// As [`Manifest::load`], for the text of a `manifest.json`; `path` names it in errors.
    pub fn from_json(text: &str, path: &Path) -> Result<Self> {
        let value: serde_json::Value = serde_json::from_str(text).map_err(|e| Error::Config {
            context: path.display().to_string(),
            message: e.to_string(),
        })?;
        let format = value.get("format").and_then(|f| f.as_u64());
        if format != Some(MANIFEST_FORMAT as u64) {
            return Err(Error::Config {
                context: path.display().to_string(),
                message: format!(
                    "manifest format {} (this farl reads format {MANIFEST_FORMAT}); run `farl pretrain` again into a new folder",
                    format.map_or("1 (no component sections)".to_string(), |f| f.to_string())
                ),
            });
        }
        let manifest: Manifest = serde_json::from_value(value).map_err(|e| Error::Config {
            context: path.display().to_string(),
            message: e.to_string(),
        })?;
        if manifest.checksum != manifest.contents_checksum() {
            return Err(Error::Config {
                context: path.display().to_string(),
                message: "was edited or is corrupt (its checksum does not match its contents); pre-train again".into(),
            });
        }
        manifest.validate(&path.display().to_string())?;
        farl_envs::check_version(
            &manifest.task,
            manifest.benchmark_version,
            path,
            "pre-train again with `farl pretrain` on data re-collected with `farl collect`",
        )?;
        Ok(manifest)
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

    /// Refuses artifacts pre-trained for another task.
    pub fn check_task(&self, task: &str, dir: &Path) -> Result<()> {
        if self.task != task {
            return Err(Error::Config {
                context: dir.display().to_string(),
                message: format!(
                    "artifacts were pre-trained for `{}`, not `{task}`",
                    self.task
                ),
            });
        }
        Ok(())
    }

    /// The records of `kind` (critics or recoveries).
    pub fn records(&self, kind: PluginKind) -> &[ComponentRecord] {
        match kind {
            PluginKind::Critic => &self.critics,
            PluginKind::Recovery => &self.recoveries,
            PluginKind::Offline => self.task_policy.as_slice(),
            _ => &[],
        }
    }

    /// The record of `kind` plugin `name`, or an error listing what the pre-training has.
    pub fn record(&self, kind: PluginKind, name: &str) -> Result<&ComponentRecord> {
        let records = self.records(kind);
        records.iter().find(|r| r.name == name).ok_or_else(|| {
            let have: Vec<&str> = records.iter().map(|r| r.name.as_str()).collect();
            Error::Config {
                context: format!("{kind} `{name}`"),
                message: format!(
                    "the pre-training did not train it (its {}: {}); add it to `farl pretrain`'s config",
                    kind.plural().replace('_', " "),
                    if have.is_empty() { "none".to_string() } else { have.join(", ") }
                ),
            }
        })
    }

    /// Adds or replaces the record of `kind` plugin `record.name`.
    pub fn set_record(&mut self, kind: PluginKind, record: ComponentRecord) {
        let list = match kind {
            PluginKind::Critic => &mut self.critics,
            PluginKind::Recovery => &mut self.recoveries,
            _ => {
                self.task_policy = Some(record);
                return;
            }
        };
        match list.iter_mut().find(|r| r.name == record.name) {
            Some(r) => *r = record,
            None => list.push(record),
        }
    }
}

/// The first `members` world models of the ensemble saved in `dir` ([`world_model_member`]).
pub fn load_world_models(dir: &Path, members: usize) -> Result<Vec<farl_models::WorldModel>> {
    use farl_models::checkpoint::Checkpoint;
    (0..members)
        .map(|k| {
            Ok(farl_models::WorldModel::load(
                dir.join(world_model_member(k)),
            )?)
        })
        .collect()
}

/// The pre-trained task policy of `dir`, checked against the task it is meant for.
pub fn load_task_policy(dir: &Path, task: &str) -> Result<farl_models::GaussianPolicy> {
    Manifest::load(dir)?.check_task(task, dir)?;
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

    fn record(name: &str, threshold: Option<f32>) -> ComponentRecord {
        ComponentRecord {
            name: name.into(),
            config: toml::from_str("horizon = 10\ngamma_risk = 0.9").unwrap(),
            threshold,
            metrics: Metrics::new().with("loss", 0.5),
        }
    }

    #[test]
    fn manifest_round_trips_and_checks_dims_task_and_records() {
        let dir = tempfile::tempdir().unwrap();
        let mut m = Manifest::new("t", 2, 1, ObsNormalizer::identity(2), Some(10.0));
        m.set_record(PluginKind::Critic, record("world-model", Some(0.4)));
        m.set_record(PluginKind::Critic, record("q-safe", Some(0.1)));
        m.set_record(PluginKind::Critic, record("world-model", Some(0.2)));
        m.set_record(PluginKind::Recovery, record("learned", None));
        m.save(dir.path()).unwrap();
        let back = Manifest::load(dir.path()).unwrap();
        assert_eq!(back.checksum, m.contents_checksum());
        assert_eq!(
            Manifest {
                checksum: 0,
                ..back.clone()
            },
            m
        );
        assert_eq!(back.critics.len(), 2, "a record is replaced, not repeated");
        let wm = back.record(PluginKind::Critic, "world-model").unwrap();
        assert_eq!(wm.threshold, Some(0.2));
        assert_eq!(wm.config["horizon"].as_integer(), Some(10));
        let err = back
            .record(PluginKind::Critic, "gentle")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("world-model, q-safe") && err.contains("gentle"),
            "{err}"
        );
        let err = m.check_dims(39, 4, "ppo").unwrap_err().to_string();
        assert!(err.contains("39-D obs"), "{err}");
        let err = m
            .check_task("bounded-push", dir.path())
            .unwrap_err()
            .to_string();
        assert!(err.contains("`t`, not `bounded-push`"), "{err}");
        let err = Manifest::load(&dir.path().join("nope"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("manifest.json"), "{err}");
    }

    #[test]
    fn a_manifest_of_arbitrary_floats_reads_back_sealed() {
        // A float that does not parse back to its own bits would break the seal of a
        // manifest that nobody edited: every metric and config value must round-trip.
        let dir = tempfile::tempdir().unwrap();
        let mut m = Manifest::new("t", 2, 1, ObsNormalizer::identity(2), Some(10.0));
        let mut x = 0.123_456_789_f64;
        let mut rec = record("world-model", Some(0.4));
        for k in 0..2000 {
            x = (x * 1.618_033_988_749_895 + 0.314_159).fract() * 10f64.powi(k % 9 - 4);
            rec.config.insert(format!("v{k}"), toml::Value::Float(x));
            rec.metrics = rec.metrics.with(format!("m{k}"), x);
        }
        m.set_record(PluginKind::Critic, rec);
        m.save(dir.path()).unwrap();
        assert_eq!(Manifest::load(dir.path()).unwrap().critics, m.critics);
    }

    #[test]
    fn an_edited_or_impossible_manifest_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let m = Manifest::new("bounded-push", 2, 1, ObsNormalizer::identity(2), Some(10.0));
        m.save(dir.path()).unwrap();
        Manifest::load(dir.path()).unwrap();
        let path = dir.path().join(MANIFEST);
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, text.replace("bounded-push", "fragile-push-wall")).unwrap();
        let err = Manifest::load(dir.path()).unwrap_err().to_string();
        assert!(err.contains("edited or is corrupt"), "{err}");
        // Sealed, but its values cannot be right.
        let mut bad = m.clone();
        bad.normalizer = ObsNormalizer::identity(3);
        bad.save(dir.path()).unwrap();
        let err = Manifest::load(dir.path()).unwrap_err().to_string();
        assert!(err.contains("3 means and 3 stds for 2-D"), "{err}");
        let mut bad = m;
        bad.obs_dim = 0;
        bad.save(dir.path()).unwrap();
        let err = Manifest::load(dir.path()).unwrap_err().to_string();
        assert!(err.contains("`obs_dim` must be in 1..="), "{err}");
    }

    #[test]
    fn a_manifest_of_another_failurebench_version_is_refused_with_what_to_do() {
        let dir = tempfile::tempdir().unwrap();
        let m = Manifest::new("bounded-push", 2, 1, ObsNormalizer::identity(2), Some(10.0));
        assert_eq!(m.benchmark_version, Some(farl_envs::FAILUREBENCH_VERSION));
        // Sealed as it was written before versions (no key: version 1), and as version 3.
        for (version, found) in [(None, 1), (Some(3), 3)] {
            Manifest {
                benchmark_version: version,
                ..m.clone()
            }
            .save(dir.path())
            .unwrap();
            let err = Manifest::load(dir.path()).unwrap_err();
            assert!(
                matches!(err, Error::BenchmarkVersion { found: f, expected: 2, .. } if f == found),
                "{err}"
            );
            let msg = err.to_string();
            assert!(
                msg.contains(&format!(
                    "manifest.json: FailureBench version {found}, this build is version 2"
                )) && msg.contains("farl pretrain"),
                "{msg}"
            );
        }
        // A toy env's manifest has no version and needs none.
        let toy = Manifest::new("toy-reach", 2, 1, ObsNormalizer::identity(2), None);
        assert_eq!(toy.benchmark_version, None);
        toy.save(dir.path()).unwrap();
        let text = std::fs::read_to_string(dir.path().join(MANIFEST)).unwrap();
        assert!(!text.contains("benchmark_version"), "{text}");
        Manifest::load(dir.path()).unwrap();
    }

    #[test]
    fn a_manifest_of_the_old_format_is_refused_with_what_to_do() {
        let dir = tempfile::tempdir().unwrap();
        let old = serde_json::json!({"task": "t", "obs_dim": 2, "act_dim": 1,
            "normalizer": ObsNormalizer::identity(2), "expert_return": null, "epsilon_safe": 0.3});
        std::fs::write(dir.path().join(MANIFEST), old.to_string()).unwrap();
        let err = Manifest::load(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("format 1") && err.contains("farl pretrain"),
            "{err}"
        );
    }
}
