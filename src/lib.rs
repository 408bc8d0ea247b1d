//! farl: failure-aware offline-to-online reinforcement learning for robot manipulation.
//!
//! This facade re-exports the workspace crates so that a researcher's example or downstream crate
//! depends on `farl` alone:
//! - [`core`]: traits, registry, config, datasets (MCAP);
//! - [`envs`]: FailureBench on rapier3d;
//! - [`models`]: dfdx networks and the world model;
//! - [`algos`]: Uni-O4, PPO, the FARL shield, critics, recoveries, safe-RL baselines;
//! - [`hw`]: Robot implementations, the mock Franka server, RobotEnv;
//! - [`mod@bench`]: the `farl bench` experiment runner, its results, report, figures and Slurm sweeps;
//! - [`cli`]: the `farl` command line, callable from a researcher's own binary.

#![warn(missing_docs)]

pub mod bench;
pub mod cli;

pub use farl_algos as algos;
pub use farl_core as core;
pub use farl_envs as envs;
pub use farl_hw as hw;
pub use farl_models as models;

/// Names every plugin crate so the linker keeps their `inventory` registrations (a crate the
/// binary never names is dropped with its plugins). Call it once before using the registry; it
/// costs nothing ([`cli::main`] calls it).
pub fn link_all() {
    farl_core::link();
    farl_envs::link();
    farl_models::link();
    farl_algos::link();
    farl_hw::link();
}
