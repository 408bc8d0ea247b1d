//! farl-core: the vocabulary every farl crate shares.
//!
//! The traits ([`Env`], [`Policy`], [`SafetyCritic`], [`RecoveryPolicy`], [`Learner`],
//! [`OfflineLearner`], [`Robot`]), what offline training is given ([`FitContext`]), the
//! plain data they exchange ([`EnvSpec`], [`StepResult`], [`Dataset`], [`Metrics`]), the plugin
//! [`registry`] through which interchangeable implementations are picked by name, the typed
//! experiment [`config`], and MCAP storage for datasets and logs ([`io`]).
//!
//! This crate depends on no other farl crate, so a researcher can implement a component against it
//! alone and unit-test it in isolation.

#![warn(missing_docs)]

pub mod config;
pub mod critic;
pub mod dataset;
pub mod env;
pub mod error;
pub mod factory;
pub mod failure;
pub mod fit;
pub mod io;
pub mod learner;
pub mod metrics;
pub mod offline;
pub mod policy;
pub mod recovery;
pub mod registry;
pub mod rng;
pub mod robot;
pub mod stats;
pub mod validate;

pub use config::{ExperimentConfig, PluginRef, ShieldConfig};
pub use critic::SafetyCritic;
pub use dataset::{Dataset, DatasetStats, DemoKind, Episode, ObsNormalizer, TransitionRef};
pub use env::{Env, EnvSnapshot, EnvSpec, EpisodeSummary, StepResult, VecEnv};
pub use error::{Error, Result};
pub use factory::{make_envs, EnvFactory, RegistryEnvs};
pub use failure::{FailureKind, InvalidFailureKind};
pub use fit::{FitContext, OfflineData, Requirement};
pub use learner::{Learner, StepBatch};
pub use metrics::Metrics;
pub use offline::OfflineLearner;
pub use policy::{ActMode, Policy};
pub use recovery::RecoveryPolicy;
pub use registry::{BuildContext, PluginKind};
pub use robot::{
    ArmMode, ArmState, CartesianVelocityConfig, MotionHandle, Robot, RobotError, RobotLimits, Twist,
};

/// Re-exported because [`Twist`], [`ArmState`] and the robot configs speak nalgebra: a downstream
/// robot implementation uses exactly this version through `farl_core::nalgebra`.
pub use nalgebra;

/// Re-exported so the registration macros work from any downstream crate without it naming
/// `inventory` itself.
#[doc(hidden)]
pub use inventory;

/// Referenced by the facade so the linker keeps this crate's `inventory` registrations.
pub fn link() {}
