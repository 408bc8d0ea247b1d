//! How actions drive the hand: the two control modes of FailureBench and the sizes that follow
//! from them (observation, action, rate, episode length).

use crate::env::{SIM_ACT_DIM, SIM_MAX_EPISODE_STEPS, SIM_OBS_DIM, SIM_SUBSTEPS};
use crate::franka;

/// The control mode of a task.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Control {
    /// The simulated Sawyer-style tasks: 80 Hz mocap position deltas plus a gripper command
    /// (`[dx, dy, dz, grip]`), MetaWorld's 39-D observation, 500 steps.
    Mocap,
    /// The Franka twins: 5 Hz Cartesian hand velocity (`[vx, vy, vz]`), a 15-D observation of
    /// positions only, 100 steps.
    Velocity,
}

impl Control {
    /// Observation length.
    pub const fn obs_dim(self) -> usize {
        match self {
            Control::Mocap => SIM_OBS_DIM,
            Control::Velocity => franka::OBS_DIM,
        }
    }

    /// Action length.
    pub const fn act_dim(self) -> usize {
        match self {
            Control::Mocap => SIM_ACT_DIM,
            Control::Velocity => franka::ACT_DIM,
        }
    }

    /// Control steps per second.
    pub const fn control_hz(self) -> f32 {
        match self {
            Control::Mocap => 80.0,
            Control::Velocity => franka::CONTROL_HZ,
        }
    }

    /// Physics steps of [`crate::scene::PHYSICS_DT`] per control step.
    pub const fn substeps(self) -> usize {
        match self {
            Control::Mocap => SIM_SUBSTEPS,
            Control::Velocity => franka::SUBSTEPS,
        }
    }

    /// Episode length (control steps) unless the task config overrides it.
    pub const fn max_episode_steps(self) -> usize {
        match self {
            Control::Mocap => SIM_MAX_EPISODE_STEPS,
            Control::Velocity => franka::MAX_EPISODE_STEPS,
        }
    }
}
