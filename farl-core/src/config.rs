//! Typed experiment configuration in TOML.
//!
//! ```toml
//! task = "bounded-push"
//! method = "farl"
//! seed = 0               # the run: seed-0 of `farl bench`
//! data_seed = 0          # the data seed the pre-training was made with
//!
//! [env]                  # options of the env plugin named by `task` (or by `name`: see below)
//! failure_ends_episode = true
//!
//! [learner]
//! name = "ppo"           # registry name; every other key goes to the plugin's typed config
//! clip = 0.2
//!
//! [critic]
//! name = "world-model"
//! threshold = 0.3
//!
//! [recovery]
//! name = "learned"
//!
//! [shield]               # how control passes between the task and the recovery policy
//! hold_steps = 3         # the recovery keeps control 3 more steps after an alarm
//! ```
//!
//! The `[env]` section may name another env plugin that scores the task, e.g. a robot:
//!
//! ```toml
//! task = "franka-fragile-push-wall"
//! [env]
//! name = "robot"
//! robot = { name = "franka", addr = "192.168.1.2:1337" }
//! ```
//!
//! Unknown top-level keys are errors here; unknown plugin keys are errors when the plugin parses its
//! section (every farl plugin config denies unknown fields).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::factory::RegistryEnvs;
use crate::registry::PluginConfig;
use crate::rng::Stream;

/// A registry name plus the plugin's own options.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "toml::Table", into = "toml::Table")]
pub struct PluginRef {
    /// Registry name.
    pub name: String,
    /// Remaining keys of the section, parsed by the plugin.
    pub config: PluginConfig,
}

impl PluginRef {
    /// A reference with default options.
    pub fn named(name: impl Into<String>) -> Self {
        Self {
            name: name.into(),
            config: PluginConfig::new(),
        }
    }
}

impl PluginRef {
    /// A reference whose options are a typed config, written as its TOML section.
    pub fn with_config<T: Serialize>(name: impl Into<String>, cfg: &T) -> Result<Self> {
        let name = name.into();
        match toml::Value::try_from(cfg) {
            Ok(toml::Value::Table(config)) => Ok(Self { name, config }),
            Ok(other) => Err(Error::Config {
                context: format!("`{name}`"),
                message: format!(
                    "a plugin config must be a table, not a {}",
                    other.type_str()
                ),
            }),
            Err(e) => Err(Error::Config {
                context: format!("`{name}`"),
                message: e.to_string(),
            }),
        }
    }
}

impl TryFrom<toml::Table> for PluginRef {
    type Error = String;
    fn try_from(mut table: toml::Table) -> std::result::Result<Self, String> {
        match table.remove("name") {
            Some(toml::Value::String(name)) => Ok(Self {
                name,
                config: table,
            }),
            Some(other) => Err(format!(
                "plugin `name` must be a string, found {}",
                other.type_str()
            )),
            None => Err("plugin section is missing its `name` key".into()),
        }
    }
}

impl From<PluginRef> for toml::Table {
    fn from(p: PluginRef) -> Self {
        let mut t = p.config;
        t.insert("name".into(), toml::Value::String(p.name));
        t
    }
}

/// One experiment: which task, which method, and the registry names that compose it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Env registry name (e.g. `bounded-push`).
    pub task: String,
    /// Method label used in reports (e.g. `farl`, `uni-o4`).
    pub method: String,
    /// The run's index under `data_seed` (`farl bench`'s `seed-<k>`); with it, the run seed
    /// [`ExperimentConfig::run_seed`] seeds everything stochastic in the run.
    #[serde(default)]
    pub seed: u64,
    /// The data seed of the demos and pre-training the run starts from (0 by default).
    #[serde(default)]
    pub data_seed: u64,
    /// Options for the env plugin named by `task`, or, with a `name` key, the env plugin of that
    /// name and its options (e.g. `robot`, which scores `task` on an arm).
    #[serde(default)]
    pub env: PluginConfig,
    /// The online learner.
    pub learner: PluginRef,
    /// The safety critic of the shield (none = unshielded).
    #[serde(default)]
    pub critic: Option<PluginRef>,
    /// The recovery policy of the shield (required when `critic` is set).
    #[serde(default)]
    pub recovery: Option<PluginRef>,
    /// How the shield hands control back and forth (shielded methods only).
    #[serde(default)]
    pub shield: ShieldConfig,
}

/// How the shield hands control between the task policy and the recovery policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ShieldConfig {
    /// Steps the recovery keeps control after an alarm (C_H > ε_safe), even where the task
    /// action is rated safe again (default 0: the paper's per-step rule). A hold cuts failures
    /// but costs return, because every alarm, false ones included, takes control from the task
    /// policy (see docs/notes.md).
    pub hold_steps: usize,
    /// Hysteresis: once the recovery has control, it keeps it while C_H of the task's proposal
    /// stays above this fraction of ε_safe (default 1: release as soon as it is back under
    /// ε_safe).
    pub release_fraction: f32,
}

impl Default for ShieldConfig {
    fn default() -> Self {
        Self {
            hold_steps: DEFAULT_HOLD_STEPS,
            release_fraction: 1.0,
        }
    }
}

/// [`ShieldConfig::hold_steps`] by default.
pub const DEFAULT_HOLD_STEPS: usize = 0;

impl ExperimentConfig {
    /// Parses TOML text; `context` names the source in errors.
    pub fn from_toml_str(text: &str, context: &str) -> Result<Self> {
        let cfg: Self = toml::from_str(text).map_err(|e| Error::Config {
            context: context.to_string(),
            message: e.to_string().trim().to_string(),
        })?;
        cfg.validate(context)?;
        Ok(cfg)
    }

    /// Reads and parses a TOML file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Checks cross-field rules (a shield needs both halves) and the shield's values.
    pub fn validate(&self, context: &str) -> Result<()> {
        if self.critic.is_some() != self.recovery.is_some() {
            return Err(Error::Config {
                context: context.to_string(),
                message: "a shield needs both `critic` and `recovery` sections (or neither)".into(),
            });
        }
        for (key, name) in [("task", &self.task), ("method", &self.method)] {
            if name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.') {
                return Err(Error::Config {
                    context: context.to_string(),
                    message: format!("`{key}` must be a plain name, got `{name}`"),
                });
            }
        }
        let c = crate::validate::Checker::new(format!("{context} [shield]"));
        c.in_range("release_fraction", self.shield.release_fraction, 0.0, 1.0)?;
        c.count("hold_steps", self.shield.hold_steps, 0, 1_000_000)
    }

    /// The seed of the whole run: [`Stream::run_seed`] of `data_seed` and `seed`.
    pub fn run_seed(&self) -> u64 {
        Stream::run_seed(self.data_seed, self.seed)
    }

    /// The env plugin the run is made of: the one `[env] name` names, else the task's.
    pub fn env_plugin(&self) -> Result<RegistryEnvs> {
        env_plugin(&self.task, &self.env)
    }

    /// Serialises back to TOML (used to record the exact config next to results).
    pub fn to_toml_string(&self) -> String {
        toml::to_string_pretty(self).expect("ExperimentConfig is always representable in TOML")
    }
}

/// The env plugin of a config's `task` and `[env]` section: the one `[env] name` names (with the
/// section's other keys as its options), else the task's.
pub fn env_plugin(task: &str, env: &PluginConfig) -> Result<RegistryEnvs> {
    let mut config = env.clone();
    match config.remove("name") {
        None => Ok(RegistryEnvs::new(task, config)),
        Some(toml::Value::String(name)) => Ok(RegistryEnvs::new(name, config)),
        Some(other) => Err(Error::Config {
            context: "[env]".into(),
            message: format!("`name` must be a string, found {}", other.type_str()),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FARL: &str = r#"
task = "bounded-push"
method = "farl"
seed = 3

[learner]
name = "ppo"
clip = 0.2

[critic]
name = "world-model"
threshold = 0.3

[recovery]
name = "learned"
"#;

    #[test]
    fn parses_and_round_trips() {
        let c = ExperimentConfig::from_toml_str(FARL, "farl.toml").unwrap();
        assert_eq!(c.learner.name, "ppo");
        assert_eq!(c.learner.config["clip"].as_float(), Some(0.2));
        assert_eq!(c.critic.as_ref().unwrap().name, "world-model");
        assert!(!c.learner.config.contains_key("name"));
        let back = ExperimentConfig::from_toml_str(&c.to_toml_string(), "round trip").unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn the_env_is_the_tasks_unless_the_section_names_another() {
        let c = ExperimentConfig::from_toml_str(FARL, "farl.toml").unwrap();
        assert_eq!(
            c.env_plugin().unwrap(),
            RegistryEnvs::new("bounded-push", Default::default())
        );
        let text = format!("{FARL}\n[env]\nname = \"robot\"\nrobot = {{ name = \"franka\" }}\n");
        let c = ExperimentConfig::from_toml_str(&text, "robot.toml").unwrap();
        let env = c.env_plugin().unwrap();
        assert_eq!(env.name, "robot");
        assert!(env.config.contains_key("robot") && !env.config.contains_key("name"));
        assert_eq!(c.run_seed(), Stream::run_seed(0, 3));
    }

    #[test]
    fn unknown_top_level_key_is_named() {
        let text = FARL.replace("seed = 3", "sede = 3");
        let err = ExperimentConfig::from_toml_str(&text, "farl.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("farl.toml"), "{err}");
        assert!(err.contains("sede"), "{err}");
    }

    #[test]
    fn missing_plugin_name_and_half_shield_are_errors() {
        let text = FARL.replace("name = \"ppo\"\n", "");
        let err = ExperimentConfig::from_toml_str(&text, "x")
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing its `name`"), "{err}");
        let text = FARL.replace("[recovery]\nname = \"learned\"\n", "");
        let err = ExperimentConfig::from_toml_str(&text, "x")
            .unwrap_err()
            .to_string();
        assert!(err.contains("both `critic` and `recovery`"), "{err}");
    }
}
