//! The arm-agnostic real-time robot interface. farl-hw implements it for a Franka
//! Panda over an FCI-style protocol and for an in-process simulated Panda; other arms implement it
//! the same way (see `examples/custom_robot.rs`).

use nalgebra::{Isometry3, Vector3};
use serde::{Deserialize, Serialize};

/// A Cartesian velocity of the end effector in the base frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    /// Linear velocity, m/s.
    pub linear: Vector3<f64>,
    /// Angular velocity, rad/s.
    pub angular: Vector3<f64>,
}

impl Twist {
    /// The zero twist.
    pub fn zero() -> Self {
        Self::default()
    }
    /// A purely translational twist.
    pub fn linear(x: f64, y: f64, z: f64) -> Self {
        Self {
            linear: Vector3::new(x, y, z),
            angular: Vector3::zeros(),
        }
    }
    /// True when every component is finite (NaN/inf twists are refused before they reach a robot).
    pub fn is_finite(&self) -> bool {
        self.linear
            .iter()
            .chain(self.angular.iter())
            .all(|v| v.is_finite())
    }
}

/// What the arm is doing, as the controller reports it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum ArmMode {
    /// Not one of the modes below.
    #[default]
    Other,
    /// Powered, not moving under external command.
    Idle,
    /// Executing a motion.
    Move,
    /// Hand-guiding.
    Guiding,
    /// A safety reflex stopped the arm.
    Reflex,
    /// The user pressed the stop button.
    UserStopped,
    /// Recovering from an error.
    AutomaticErrorRecovery,
}

/// A snapshot of the arm's state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArmState {
    /// End-effector pose in the base frame.
    pub ee_pose: Isometry3<f64>,
    /// End-effector velocity.
    pub ee_twist: Twist,
    /// Joint positions, rad (length = degrees of freedom).
    pub q: Vec<f64>,
    /// Joint velocities, rad/s.
    pub dq: Vec<f64>,
    /// Controller mode.
    pub mode: ArmMode,
    /// Names of active error flags (empty when healthy).
    pub errors: Vec<String>,
    /// Robot clock, s. Slow loops (a 5 Hz policy) pace themselves on it rather than on wall
    /// time, so a lockstep simulator or mock can run faster than real time.
    pub time: f64,
}

/// Hard limits of an arm, used for client-side rate limiting.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotLimits {
    /// Joint lower limits, rad.
    pub q_min: Vec<f64>,
    /// Joint upper limits, rad.
    pub q_max: Vec<f64>,
    /// Joint velocity limits, rad/s.
    pub dq_max: Vec<f64>,
    /// Max end-effector translational velocity, m/s.
    pub max_linear_velocity: f64,
    /// Max translational acceleration, m/s².
    pub max_linear_acceleration: f64,
    /// Max translational jerk, m/s³.
    pub max_linear_jerk: f64,
    /// Max rotational velocity, rad/s.
    pub max_angular_velocity: f64,
    /// Max rotational acceleration, rad/s².
    pub max_angular_acceleration: f64,
    /// Max rotational jerk, rad/s³.
    pub max_angular_jerk: f64,
}

/// Options of a Cartesian-velocity motion driven by a slow policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CartesianVelocityConfig {
    /// User envelope on translational speed, m/s, on top of the arm's limits (default 0.25).
    pub max_linear_speed: f64,
    /// User envelope on rotational speed, rad/s (default 0.5).
    pub max_angular_speed: f64,
    /// Low-pass cutoff of the commanded twist, Hz (default 100).
    pub cutoff_hz: f64,
    /// Rate at which the policy writes targets, Hz (default 5); a target older than two periods
    /// ramps to zero.
    pub policy_hz: f64,
    /// Lower corner of the end-effector workspace box, base frame, m (default 0.25, −0.4, 0.02).
    pub workspace_min: Vector3<f64>,
    /// Upper corner of the workspace box (default 0.8, 0.4, 0.6).
    pub workspace_max: Vector3<f64>,
}

impl Default for CartesianVelocityConfig {
    fn default() -> Self {
        Self {
            max_linear_speed: 0.25,
            max_angular_speed: 0.5,
            cutoff_hz: 100.0,
            policy_hz: 5.0,
            workspace_min: Vector3::new(0.25, -0.4, 0.02),
            workspace_max: Vector3::new(0.8, 0.4, 0.6),
        }
    }
}

/// Everything a robot can report as going wrong.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum RobotError {
    /// A safety reflex aborted the motion.
    #[error("robot reflex: {}", reasons.join(", "))]
    Reflex {
        /// Names of the reflex reasons reported by the controller.
        reasons: Vec<String>,
    },
    /// The user stop was pressed.
    #[error("user stop pressed")]
    UserStop,
    /// The controller rejected the command.
    #[error("command rejected: {0}")]
    Rejected(String),
    /// Socket errors and timeouts.
    #[error("network error: {0}")]
    Network(String),
    /// Malformed or unexpected messages.
    #[error("protocol error: {0}")]
    Protocol(String),
    /// The controller speaks another protocol version.
    #[error("incompatible protocol version: server {server}, client {client}")]
    IncompatibleVersion {
        /// Version the server announced.
        server: u16,
        /// Version this client speaks.
        client: u16,
    },
    /// A command refused on the client side (NaN, out of range, wrong state).
    #[error("invalid command: {0}")]
    InvalidCommand(String),
}

/// A running Cartesian-velocity motion. The real-time loop runs elsewhere (a thread or a remote
/// controller); the policy only writes targets into it.
pub trait MotionHandle: Send {
    /// Replaces the target twist (single-slot: the newest target wins). Non-finite twists are refused.
    fn set_target(&self, twist: Twist) -> Result<(), RobotError>;
    /// Asks the motion to ramp down and finish.
    fn stop(&mut self) -> Result<(), RobotError>;
    /// Waits for the motion to end and reports how it ended.
    fn join(self: Box<Self>) -> Result<(), RobotError>;
    /// Errors raised by the real-time loop so far, without stopping (None while healthy).
    fn poll_error(&self) -> Option<RobotError>;
}

/// A real-time arm. Implement this for another vendor's arm to drive it with `RobotEnv`.
pub trait Robot: Send {
    /// Opens the connection and performs the handshake.
    fn connect(&mut self) -> Result<(), RobotError>;
    /// Reads the newest state.
    fn read_state(&mut self) -> Result<ArmState, RobotError>;
    /// The arm's hard limits.
    fn limits(&self) -> &RobotLimits;
    /// Starts a Cartesian-velocity motion whose target the caller updates.
    fn start_cartesian_velocity(
        &mut self,
        config: &CartesianVelocityConfig,
    ) -> Result<Box<dyn MotionHandle>, RobotError>;
    /// Stops any motion.
    fn stop(&mut self) -> Result<(), RobotError>;
    /// Clears a reflex so motions can be started again.
    fn recover(&mut self) -> Result<(), RobotError>;

    /// Lets `duration` seconds of *robot* time pass. Real arms wait until their clock has
    /// advanced (this default polls [`Robot::read_state`]); simulated arms override it to step
    /// themselves, so a slow loop built on it is deterministic and faster than real time.
    fn wait_for(&mut self, duration: f64) -> Result<(), RobotError> {
        let start = self.read_state()?.time;
        let mut last = start;
        let mut last_progress = std::time::Instant::now();
        while last - start < duration - 1e-9 {
            std::thread::sleep(std::time::Duration::from_micros(200));
            let now = self.read_state()?.time;
            if now > last {
                last = now;
                last_progress = std::time::Instant::now();
            } else if last_progress.elapsed() > std::time::Duration::from_secs(2) {
                return Err(RobotError::Network(
                    "robot clock has not advanced for 2 s".into(),
                ));
            }
        }
        Ok(())
    }
}
