//! FailureBench on rapier3d (DESIGN §4): four simulated manipulation tasks whose failures are
//! detected from the physics, three 5 Hz Franka twins, scripted expert and recovery policies,
//! demonstration collection, rendering and a throughput benchmark.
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

pub mod bench;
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

pub use env::{action_echo_dims, FailureBench, TaskConfig};
pub use error::EnvError;
pub use tasks::Task;

/// Referenced by the facade so the linker keeps this crate's registrations (DESIGN §9).
pub fn link() {}
