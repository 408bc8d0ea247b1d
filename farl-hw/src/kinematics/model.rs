//! A kinematic Panda that executes Cartesian-velocity commands the way FCI does: each command is
//! checked (finite, velocity/acceleration/jerk against the limits by finite differences), turned
//! into joint velocities by damped least squares, checked against the joint limits and
//! integrated. Shared by the mock Franka and `sim-panda` so both enforce the same rules.

use farl_core::RobotLimits;
use nalgebra::{Isometry3, Vector6};

use super::{dls_velocity, forward, hand_transform, jacobian, panda_limits, DOF};
use crate::franka::protocol::realtime::{
    error_name, ERR_CARTESIAN_MG_ACCELERATION, ERR_CARTESIAN_MG_JERK, ERR_CARTESIAN_MG_VELOCITY,
    ERR_JOINT_VELOCITY,
};
use crate::safety::{MotionDerivatives, MotionPeaks, DT};

/// Damping of the IK, chosen so that near-singular poses give bounded joint velocities.
pub(crate) const IK_DAMPING: f64 = 0.02;

/// Why a command stopped the arm.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Violation {
    /// A commanded value was NaN or infinite.
    NotFinite,
    /// Commanded Cartesian velocity over the limit.
    CartesianVelocity,
    /// Commanded Cartesian acceleration over the limit.
    CartesianAcceleration,
    /// Commanded Cartesian jerk over the limit.
    CartesianJerk,
    /// The joint velocities needed exceed the joint limits.
    JointVelocity,
    /// A joint would leave its position range.
    JointPosition,
}

impl Violation {
    /// The FCI error bit this violation raises (None for NotFinite, which aborts without a
    /// reflex).
    pub fn error_bit(self) -> Option<usize> {
        match self {
            Violation::NotFinite => None,
            Violation::CartesianVelocity => Some(ERR_CARTESIAN_MG_VELOCITY),
            Violation::CartesianAcceleration => Some(ERR_CARTESIAN_MG_ACCELERATION),
            Violation::CartesianJerk => Some(ERR_CARTESIAN_MG_JERK),
            Violation::JointVelocity => Some(ERR_JOINT_VELOCITY),
            Violation::JointPosition => Some(0),
        }
    }

    /// The reflex reason's name.
    pub fn reason(self) -> String {
        match self.error_bit() {
            Some(b) => error_name(b),
            None => "non_finite_command".into(),
        }
    }
}

/// The simulated arm.
#[derive(Clone, Debug)]
pub struct PandaModel {
    /// Joint positions.
    pub q: [f64; DOF],
    /// Flange to end effector.
    pub tool: Isometry3<f64>,
    /// Last commanded twist and its acceleration.
    pub deriv: MotionDerivatives,
    limits: RobotLimits,
}

impl PandaModel {
    /// An arm at `q` with the Franka Hand.
    pub fn new(q: [f64; DOF]) -> Self {
        Self {
            q,
            tool: hand_transform(),
            deriv: MotionDerivatives::default(),
            limits: panda_limits(),
        }
    }

    /// End-effector pose.
    pub fn pose(&self) -> Isometry3<f64> {
        forward(&self.q, &self.tool)
    }

    /// Forgets the commanded velocity (a new motion starts from rest).
    pub fn reset_motion(&mut self) {
        self.deriv = MotionDerivatives::default();
    }

    /// Executes one commanded twist for one cycle. Returns the command's peaks (for statistics)
    /// alongside the outcome.
    pub fn command(&mut self, v: &Vector6<f64>) -> (MotionPeaks, Result<(), Violation>) {
        if !v.iter().all(|x| x.is_finite()) {
            return (MotionPeaks::default(), Err(Violation::NotFinite));
        }
        let peaks = self.deriv.push(*v);
        let l = &self.limits;
        // 1% + epsilon slack, like a controller's tolerance for rounding.
        let over = |x: f64, lim: f64| x > lim * 1.01 + 1e-9;
        let check = if over(peaks.velocity[0], l.max_linear_velocity)
            || over(peaks.velocity[1], l.max_angular_velocity)
        {
            Err(Violation::CartesianVelocity)
        } else if over(peaks.acceleration[0], l.max_linear_acceleration)
            || over(peaks.acceleration[1], l.max_angular_acceleration)
        {
            Err(Violation::CartesianAcceleration)
        } else if over(peaks.jerk[0], l.max_linear_jerk) || over(peaks.jerk[1], l.max_angular_jerk)
        {
            Err(Violation::CartesianJerk)
        } else {
            self.integrate(v)
        };
        if check.is_err() {
            self.reset_motion();
        }
        (peaks, check)
    }

    /// A cycle without a command: continue with constant acceleration, adding no jerk.
    pub fn coast(&mut self) -> Result<(), Violation> {
        let v = self.deriv.v + self.deriv.a * DT;
        self.deriv.v = v;
        self.integrate(&v)
    }

    fn integrate(&mut self, v: &Vector6<f64>) -> Result<(), Violation> {
        let dq = dls_velocity(&jacobian(&self.q, &self.tool), v, IK_DAMPING);
        if dq
            .iter()
            .zip(self.limits.dq_max.iter())
            .any(|(x, m)| x.abs() > *m)
        {
            return Err(Violation::JointVelocity);
        }
        let mut next = self.q;
        for i in 0..DOF {
            next[i] += dq[i] * DT;
            if next[i] < self.limits.q_min[i] || next[i] > self.limits.q_max[i] {
                return Err(Violation::JointPosition);
            }
        }
        self.q = next;
        Ok(())
    }
}
