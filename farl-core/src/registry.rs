//! The plugin registry. Interchangeable implementations (envs, critics, recoveries, learners,
//! robots) register a name, a one-line summary and a typed build function with one macro call, in
//! any crate; configs then pick them by name.
//!
//! ```ignore
//! #[derive(serde::Deserialize)]
//! #[serde(deny_unknown_fields)]
//! struct MyCriticConfig { threshold: f32 }
//!
//! fn build(cfg: MyCriticConfig, ctx: &farl_core::BuildContext) -> farl_core::Result<Box<dyn SafetyCritic>> { ... }
//!
//! farl_core::register_critic!("my-critic", "what it does in one line", MyCriticConfig, build);
//! ```
//!
//! The config type is parsed from the plugin's TOML section with serde; `#[serde(deny_unknown_fields)]`
//! turns a misspelt key into an error naming it. An empty section means "all defaults", so config types
//! should carry `#[serde(default)]`. Components that `farl pretrain` trains (critics, recoveries,
//! offline learners) also derive `Serialize`: the pre-training records each one's whole config,
//! defaults filled in ([`resolve_config`]), so fine-tuning builds it as it was trained.

use std::fmt;
use std::path::PathBuf;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::critic::SafetyCritic;
use crate::env::{Env, EnvSpec};
use crate::error::{Error, Result};
use crate::learner::Learner;
use crate::offline::OfflineLearner;
use crate::recovery::RecoveryPolicy;
use crate::robot::Robot;

/// The six plugin collections.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PluginKind {
    /// [`Env`] implementations (simulated tasks, robot envs).
    Env,
    /// [`SafetyCritic`] implementations.
    Critic,
    /// [`RecoveryPolicy`] implementations.
    Recovery,
    /// [`Learner`] implementations.
    Learner,
    /// [`Robot`] implementations.
    Robot,
    /// [`OfflineLearner`] implementations (the task policy's offline training).
    Offline,
}

impl PluginKind {
    /// All kinds, in the order `farl list` prints them.
    pub const ALL: [PluginKind; 6] = [
        PluginKind::Env,
        PluginKind::Critic,
        PluginKind::Recovery,
        PluginKind::Learner,
        PluginKind::Offline,
        PluginKind::Robot,
    ];

    /// Plural key used in `farl list --json` (`envs`, `critics`, ...).
    pub fn plural(self) -> &'static str {
        match self {
            PluginKind::Env => "envs",
            PluginKind::Critic => "critics",
            PluginKind::Recovery => "recoveries",
            PluginKind::Learner => "learners",
            PluginKind::Robot => "robots",
            PluginKind::Offline => "offline_learners",
        }
    }
}

impl fmt::Display for PluginKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PluginKind::Env => "env",
            PluginKind::Critic => "critic",
            PluginKind::Recovery => "recovery",
            PluginKind::Learner => "learner",
            PluginKind::Robot => "robot",
            PluginKind::Offline => "offline learner",
        })
    }
}

/// What a build function may need beyond its own config section.
#[derive(Clone, Debug, Default)]
pub struct BuildContext {
    /// Seed for every stochastic part of the component.
    pub seed: u64,
    /// The env the component will work with (critics, recoveries and learners size their
    /// networks from it).
    pub env_spec: Option<EnvSpec>,
    /// Folder of pre-trained artifacts to load from (checkpoints written by `save`).
    pub artifacts: Option<PathBuf>,
}

impl BuildContext {
    /// A context with only a seed.
    pub fn with_seed(seed: u64) -> Self {
        Self {
            seed,
            ..Self::default()
        }
    }

    /// The env spec, or an error naming the component that needed it.
    pub fn require_spec(&self, component: &str) -> Result<&EnvSpec> {
        self.env_spec.as_ref().ok_or_else(|| Error::Config {
            context: component.to_string(),
            message: "needs an env spec in its BuildContext".into(),
        })
    }
}

/// A plugin's TOML section (keys other than `name`).
pub type PluginConfig = toml::Table;

/// Parses a plugin section into the plugin's typed config, naming the plugin in errors.
pub fn parse_config<T: DeserializeOwned>(
    kind: PluginKind,
    name: &str,
    table: &PluginConfig,
) -> Result<T> {
    T::deserialize(toml::Value::Table(table.clone())).map_err(|e| Error::Config {
        context: format!("{kind} `{name}`"),
        message: e.to_string().trim().to_string(),
    })
}

/// Common shape of registry entries.
pub trait PluginEntry: inventory::Collect {
    /// Which collection.
    const KIND: PluginKind;
    /// Registry name.
    fn name(&self) -> &'static str;
    /// One-line description.
    fn summary(&self) -> &'static str;
}

macro_rules! plugin_entry {
    ($(#[$doc:meta])* $entry:ident, $kind:expr, $trait_obj:ty) => {
        $(#[$doc])*
        pub struct $entry {
            /// Registry name.
            pub name: &'static str,
            /// One-line description.
            pub summary: &'static str,
            /// Parses the section and builds the component.
            pub build: fn(&PluginConfig, &BuildContext) -> Result<$trait_obj>,
        }
        plugin_entry!(@impl $entry, $kind);
    };
    ($(#[$doc:meta])* $entry:ident, $kind:expr, $trait_obj:ty, recorded) => {
        $(#[$doc])*
        pub struct $entry {
            /// Registry name.
            pub name: &'static str,
            /// One-line description.
            pub summary: &'static str,
            /// Parses the section and builds the component.
            pub build: fn(&PluginConfig, &BuildContext) -> Result<$trait_obj>,
            /// Parses the section and writes it back whole, every default filled in.
            pub resolve: fn(&PluginConfig) -> Result<PluginConfig>,
        }
        plugin_entry!(@impl $entry, $kind);
    };
    (@impl $entry:ident, $kind:expr) => {
        inventory::collect!($entry);
        impl PluginEntry for $entry {
            const KIND: PluginKind = $kind;
            fn name(&self) -> &'static str {
                self.name
            }
            fn summary(&self) -> &'static str {
                self.summary
            }
        }
    };
}

plugin_entry!(
    /// Registry entry of an [`Env`].
    EnvPlugin, PluginKind::Env, Box<dyn Env>);
plugin_entry!(
    /// Registry entry of a [`SafetyCritic`].
    CriticPlugin, PluginKind::Critic, Box<dyn SafetyCritic>, recorded);
plugin_entry!(
    /// Registry entry of a [`RecoveryPolicy`].
    RecoveryPlugin, PluginKind::Recovery, Box<dyn RecoveryPolicy>, recorded);
plugin_entry!(
    /// Registry entry of a [`Learner`].
    LearnerPlugin, PluginKind::Learner, Box<dyn Learner>);
plugin_entry!(
    /// Registry entry of a [`Robot`].
    RobotPlugin, PluginKind::Robot, Box<dyn Robot>);
plugin_entry!(
    /// Registry entry of an [`OfflineLearner`].
    OfflinePlugin, PluginKind::Offline, Box<dyn OfflineLearner>, recorded);

/// Writes a typed plugin config back as a TOML section (for [`resolve_config`]).
pub fn config_to_table<T: Serialize>(
    kind: PluginKind,
    name: &str,
    cfg: &T,
) -> Result<PluginConfig> {
    let fail = |message: String| Error::Config {
        context: format!("{kind} `{name}`"),
        message,
    };
    match toml::Value::try_from(cfg) {
        Ok(toml::Value::Table(t)) => Ok(t),
        Ok(other) => Err(fail(format!(
            "its config must be a table of keys, not a {}",
            other.type_str()
        ))),
        Err(e) => Err(fail(format!("its config cannot be recorded: {e}"))),
    }
}

/// The whole config of the trained plugin `name` of `kind` (a critic, recovery or offline
/// learner) for the section `table`: parsed, then written back with every default filled in.
pub fn resolve_config(kind: PluginKind, name: &str, table: &PluginConfig) -> Result<PluginConfig> {
    match kind {
        PluginKind::Critic => (find::<CriticPlugin>(name)?.resolve)(table),
        PluginKind::Recovery => (find::<RecoveryPlugin>(name)?.resolve)(table),
        PluginKind::Offline => (find::<OfflinePlugin>(name)?.resolve)(table),
        other => Err(Error::Unsupported {
            component: format!("{other} `{name}`"),
            operation: "recording its config (only trained components are recorded)".into(),
        }),
    }
}

/// Every entry of one kind, sorted by name.
pub fn entries<E: PluginEntry>() -> Vec<&'static E> {
    let mut v: Vec<&'static E> = inventory::iter::<E>.into_iter().collect();
    v.sort_by_key(|e| e.name());
    v
}

/// Names of every entry of one kind, sorted.
pub fn names<E: PluginEntry>() -> Vec<String> {
    entries::<E>()
        .iter()
        .map(|e| e.name().to_string())
        .collect()
}

/// (name, summary) of every plugin of `kind`, sorted by name.
pub fn list(kind: PluginKind) -> Vec<(&'static str, &'static str)> {
    fn pairs<E: PluginEntry>() -> Vec<(&'static str, &'static str)> {
        entries::<E>()
            .iter()
            .map(|e| (e.name(), e.summary()))
            .collect()
    }
    match kind {
        PluginKind::Env => pairs::<EnvPlugin>(),
        PluginKind::Critic => pairs::<CriticPlugin>(),
        PluginKind::Recovery => pairs::<RecoveryPlugin>(),
        PluginKind::Learner => pairs::<LearnerPlugin>(),
        PluginKind::Robot => pairs::<RobotPlugin>(),
        PluginKind::Offline => pairs::<OfflinePlugin>(),
    }
}

/// The entry named `name`, or [`Error::UnknownPlugin`] listing the names that exist.
pub fn find<E: PluginEntry>(name: &str) -> Result<&'static E> {
    let mut found = inventory::iter::<E>
        .into_iter()
        .filter(|e| e.name() == name);
    match (found.next(), found.next()) {
        (Some(e), None) => Ok(e),
        (Some(_), Some(_)) => Err(Error::Config {
            context: format!("{} registry", E::KIND),
            message: format!("`{name}` is registered more than once"),
        }),
        (None, _) => Err(Error::UnknownPlugin {
            kind: E::KIND,
            name: name.to_string(),
            available: names::<E>(),
        }),
    }
}

/// Builds the env registered as `name`.
pub fn build_env(name: &str, cfg: &PluginConfig, ctx: &BuildContext) -> Result<Box<dyn Env>> {
    (find::<EnvPlugin>(name)?.build)(cfg, ctx)
}
/// Builds the critic registered as `name`.
pub fn build_critic(
    name: &str,
    cfg: &PluginConfig,
    ctx: &BuildContext,
) -> Result<Box<dyn SafetyCritic>> {
    (find::<CriticPlugin>(name)?.build)(cfg, ctx)
}
/// Builds the recovery registered as `name`.
pub fn build_recovery(
    name: &str,
    cfg: &PluginConfig,
    ctx: &BuildContext,
) -> Result<Box<dyn RecoveryPolicy>> {
    (find::<RecoveryPlugin>(name)?.build)(cfg, ctx)
}
/// Builds the learner registered as `name`.
pub fn build_learner(
    name: &str,
    cfg: &PluginConfig,
    ctx: &BuildContext,
) -> Result<Box<dyn Learner>> {
    (find::<LearnerPlugin>(name)?.build)(cfg, ctx)
}
/// Builds the offline learner registered as `name`.
pub fn build_offline(
    name: &str,
    cfg: &PluginConfig,
    ctx: &BuildContext,
) -> Result<Box<dyn OfflineLearner>> {
    (find::<OfflinePlugin>(name)?.build)(cfg, ctx)
}
/// Builds the robot registered as `name`.
pub fn build_robot(name: &str, cfg: &PluginConfig, ctx: &BuildContext) -> Result<Box<dyn Robot>> {
    (find::<RobotPlugin>(name)?.build)(cfg, ctx)
}

#[doc(hidden)]
#[macro_export]
macro_rules! __plugin_build {
    ($kind:ident, $name:expr, $config:ty, $build:expr) => {
        |table, ctx| {
            let cfg: $config =
                $crate::registry::parse_config($crate::registry::PluginKind::$kind, $name, table)?;
            ($build)(cfg, ctx)
        }
    };
}

#[doc(hidden)]
#[macro_export]
macro_rules! __register_plugin {
    ($entry:ident, $kind:ident, $name:expr, $summary:expr, $config:ty, $build:expr) => {
        $crate::inventory::submit! {
            $crate::registry::$entry {
                name: $name,
                summary: $summary,
                build: $crate::__plugin_build!($kind, $name, $config, $build),
            }
        }
    };
    (recorded $entry:ident, $kind:ident, $name:expr, $summary:expr, $config:ty, $build:expr) => {
        $crate::inventory::submit! {
            $crate::registry::$entry {
                name: $name,
                summary: $summary,
                build: $crate::__plugin_build!($kind, $name, $config, $build),
                resolve: |table| {
                    let kind = $crate::registry::PluginKind::$kind;
                    let cfg: $config = $crate::registry::parse_config(kind, $name, table)?;
                    $crate::registry::config_to_table(kind, $name, &cfg)
                },
            }
        }
    };
}

/// Registers an [`Env`]: `register_env!("name", "summary", ConfigType, build_fn)` where
/// `build_fn(ConfigType, &BuildContext) -> Result<Box<dyn Env>>`.
#[macro_export]
macro_rules! register_env {
    ($name:expr, $summary:expr, $config:ty, $build:expr $(,)?) => {
        $crate::__register_plugin!(EnvPlugin, Env, $name, $summary, $config, $build);
    };
}
/// Registers a [`SafetyCritic`] (see [`register_env!`] for the form; the config type also
/// derives `Serialize`).
#[macro_export]
macro_rules! register_critic {
    ($name:expr, $summary:expr, $config:ty, $build:expr $(,)?) => {
        $crate::__register_plugin!(
            recorded CriticPlugin, Critic, $name, $summary, $config, $build
        );
    };
}
/// Registers a [`RecoveryPolicy`] (see [`register_critic!`]).
#[macro_export]
macro_rules! register_recovery {
    ($name:expr, $summary:expr, $config:ty, $build:expr $(,)?) => {
        $crate::__register_plugin!(
            recorded RecoveryPlugin, Recovery, $name, $summary, $config, $build
        );
    };
}
/// Registers an [`OfflineLearner`] (see [`register_critic!`]).
#[macro_export]
macro_rules! register_offline {
    ($name:expr, $summary:expr, $config:ty, $build:expr $(,)?) => {
        $crate::__register_plugin!(
            recorded OfflinePlugin, Offline, $name, $summary, $config, $build
        );
    };
}
/// Registers a [`Learner`] (see [`register_env!`] for the form).
#[macro_export]
macro_rules! register_learner {
    ($name:expr, $summary:expr, $config:ty, $build:expr $(,)?) => {
        $crate::__register_plugin!(LearnerPlugin, Learner, $name, $summary, $config, $build);
    };
}
/// Registers a [`Robot`] (see [`register_env!`] for the form).
#[macro_export]
macro_rules! register_robot {
    ($name:expr, $summary:expr, $config:ty, $build:expr $(,)?) => {
        $crate::__register_plugin!(RobotPlugin, Robot, $name, $summary, $config, $build);
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::tests::LineEnv;

    #[derive(Deserialize, Default)]
    #[serde(deny_unknown_fields, default)]
    struct LineConfig {
        #[allow(dead_code)]
        speed: f32,
    }

    fn build_line(_cfg: LineConfig, _ctx: &BuildContext) -> Result<Box<dyn Env>> {
        Ok(Box::new(LineEnv::new()))
    }

    crate::register_env!("test-line", "1-D test env", LineConfig, build_line);

    #[test]
    fn registered_env_is_found_and_built() {
        let env = build_env("test-line", &toml::Table::new(), &BuildContext::default()).unwrap();
        assert_eq!(env.spec().name, "line");
        assert!(list(PluginKind::Env).contains(&("test-line", "1-D test env")));
    }

    #[test]
    fn unknown_name_lists_registered_names() {
        let err = build_env("no-such-env", &toml::Table::new(), &BuildContext::default())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("unknown env `no-such-env`"), "{err}");
        assert!(err.contains("test-line"), "{err}");
        let err = find::<CriticPlugin>("nope").err().unwrap().to_string();
        assert!(err.contains("unknown critic `nope`"), "{err}");
    }

    #[derive(Deserialize, Serialize)]
    #[serde(deny_unknown_fields, default)]
    struct FixedConfig {
        threshold: f32,
        horizon: Option<usize>,
    }

    impl Default for FixedConfig {
        fn default() -> Self {
            Self {
                threshold: 0.25,
                horizon: None,
            }
        }
    }

    struct Fixed(f32);
    impl SafetyCritic for Fixed {
        fn threshold(&self) -> f32 {
            self.0
        }
        fn set_threshold(&mut self, e: f32) {
            self.0 = e;
        }
        fn risk_batch(
            &mut self,
            _: ndarray::ArrayView2<'_, f32>,
            _: ndarray::ArrayView2<'_, f32>,
            _: &dyn crate::Policy,
            out: &mut [f32],
        ) -> Result<()> {
            out.fill(self.0);
            Ok(())
        }
    }

    crate::register_critic!(
        "test-fixed",
        "constant risk",
        FixedConfig,
        |c: FixedConfig, _: &BuildContext| Ok(Box::new(Fixed(c.threshold)) as Box<dyn SafetyCritic>)
    );

    #[test]
    fn a_recorded_config_is_written_back_whole() {
        let full = resolve_config(PluginKind::Critic, "test-fixed", &toml::Table::new()).unwrap();
        assert_eq!(full["threshold"].as_float(), Some(0.25));
        assert!(!full.contains_key("horizon"), "unset options stay unset");
        let given: toml::Table = toml::from_str("horizon = 4").unwrap();
        let full = resolve_config(PluginKind::Critic, "test-fixed", &given).unwrap();
        assert_eq!(full["horizon"].as_integer(), Some(4));
        let critic = build_critic("test-fixed", &full, &BuildContext::default()).unwrap();
        assert_eq!(critic.threshold(), 0.25);
        let bad: toml::Table = toml::from_str("horizn = 4").unwrap();
        let err = resolve_config(PluginKind::Critic, "test-fixed", &bad).unwrap_err();
        assert!(err.to_string().contains("horizn"), "{err}");
        let err = resolve_config(PluginKind::Env, "test-line", &toml::Table::new()).unwrap_err();
        assert!(err.to_string().contains("only trained"), "{err}");
    }

    #[test]
    fn unknown_config_key_is_named() {
        let table: toml::Table = toml::from_str("sped = 1.0").unwrap();
        let err = build_env("test-line", &table, &BuildContext::default())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("env `test-line`"), "{err}");
        assert!(err.contains("sped"), "{err}");
    }
}
