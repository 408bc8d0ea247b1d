//! The Franka twins of the real-robot tasks (paper §VI.C): the same rapier scenes, but driven at
//! 5 Hz by Cartesian-velocity actions, in a Panda-sized workspace, observing only the positions a
//! camera pipeline would give. `RobotEnv` on the mock robot runs the same tasks.
//!
//! One file per twin: [`fragile_push_wall`] (`franka-fragile-push-wall`), [`disturbance`]
//! (`franka-disturbed-push`, the person moving the block) and [`turf`]
//! (`franka-bounded-soccer`, the uneven turf).

pub mod disturbance;
pub mod fragile_push_wall;
pub mod turf;

use rapier3d::prelude::Vector;

/// Control rate of the twins (the paper's real-robot policy rate).
pub const CONTROL_HZ: f32 = 5.0;
/// Physics steps per 0.2 s control step.
pub const SUBSTEPS: usize = 80;
/// Speed of a unit action, m/s (the real client's 0.25 m/s user envelope).
pub const MAX_SPEED: f32 = 0.25;
/// Episode length (20 s).
pub const MAX_EPISODE_STEPS: usize = 100;
/// Observation: hand xyz, object xyz, object xyz one step earlier, goal xyz, obstacle xyz (zeros
/// where the task has none).
pub const OBS_DIM: usize = 15;
/// Action: Cartesian velocity of the hand in [-1, 1]³ (times [`MAX_SPEED`]).
pub const ACT_DIM: usize = 3;

/// Hand workspace of the twins (table frame, m): what a Panda reaches over the table.
pub const WORKSPACE_LOW: Vector = Vector::new(-0.3, 0.4, 0.05);
/// Upper corner of the workspace.
pub const WORKSPACE_HIGH: Vector = Vector::new(0.3, 1.0, 0.3);

/// Velocity actually sent: the action times [`MAX_SPEED`], with components that would push the
/// hand out of the workspace zeroed (as the real client does).
pub fn clamp_velocity(hand: Vector, action: &[f32]) -> Vector {
    let mut v = Vector::new(action[0], action[1], action[2])
        .clamp(Vector::splat(-1.0), Vector::splat(1.0))
        * MAX_SPEED;
    for i in 0..3 {
        if (hand[i] <= WORKSPACE_LOW[i] && v[i] < 0.0)
            || (hand[i] >= WORKSPACE_HIGH[i] && v[i] > 0.0)
        {
            v[i] = 0.0;
        }
    }
    v
}
