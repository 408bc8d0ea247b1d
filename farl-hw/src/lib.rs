//! farl-hw: farl on real arms (docs/hardware.md).
//!
//! - [`franka`]: the FCI-style protocol codec (version 5) and the `franka` [`farl_core::Robot`]
//!   adapter with its 1 kHz real-time loop;
//! - [`mock`]: a mock Franka server on loopback with fault injection, for tests and dry runs;
//! - [`kinematics`]: Panda forward kinematics (official DH parameters), Jacobian, damped
//!   least-squares IK;
//! - [`safety`]: the client-side chain every command goes through (low-pass filter, jerk-limited
//!   rate limiter, user envelope, workspace box, watchdog);
//! - [`sim_panda`]: the `sim-panda` robot, in-process, no network;
//! - [`mod@env`]: `RobotEnv` = Robot + state estimator + task at 5 Hz = an [`farl_core::Env`];
//! - [`teleop`]: teleoperation devices (keyboard, gamepad, SpaceMouse, scripted) and the
//!   recorder of teleoperated demonstrations.

#![warn(missing_docs)]

pub mod env;
pub mod franka;
pub mod kinematics;
pub mod mock;
pub mod safety;
pub mod sim_panda;
pub mod teleop;

/// Referenced by the facade so the linker keeps this crate's `inventory` registrations.
pub fn link() {}
