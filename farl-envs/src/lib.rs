//! FailureBench on rapier3d: simulated manipulation tasks whose failures are detected from the
//! physics, scripted expert and recovery policies, demonstration collection, rendering and a
//! throughput benchmark. Seven tasks are built in (four simulated, three 5 Hz Franka twins); a
//! task is a [`TaskDef`] registered with [`register_task!`], in this crate or any other.
//!
//! ```no_run
//! use farl_core::Env;
//! use farl_envs::{FailureBench, Task, TaskConfig};
//! let mut env = FailureBench::new(Task::BoundedPush, TaskConfig::default());
//! let mut obs = vec![0.0; env.spec().obs_dim];
//! env.reset(7, &mut obs).unwrap();
//! let r = env.step(&[0.0, 1.0, 0.0, 1.0], &mut obs).unwrap();
//! assert_eq!(r.cost, 0.0);
//! ```

#![warn(missing_docs)]

pub mod bench;
pub mod control;
pub mod demos;
pub mod env;
pub mod error;
pub mod franka;
pub mod reference;
pub mod registry;
pub mod render;
pub mod rollout;
pub mod scene;
pub mod scripted;
pub mod tasks;
pub mod version;

pub use control::Control;
pub use env::{action_echo_dims, FailureBench, TaskConfig};
pub use error::EnvError;
pub use tasks::{Task, TaskDef};
pub use version::{check_version, FAILUREBENCH_VERSION};

/// The 3-vector of positions and velocities in FailureBench's API (rapier's), for crates that
/// call it without depending on rapier themselves.
pub use rapier3d::prelude::Vector;

/// Referenced by the facade so the linker keeps this crate's registrations (a crate the binary
/// never names is dropped with its `inventory` submissions).
pub fn link() {}

/// What [`register_task!`] expands to needs, reachable from crates that do not depend on
/// farl-core themselves.
#[doc(hidden)]
pub mod __private {
    pub use farl_core;
}
