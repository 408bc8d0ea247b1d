//! `fragile-push-wall`: MetaWorld push-wall; the puck is fragile, so any puck–wall contact is a
//! failure (DESIGN §4).

use rand::Rng;
use rapier3d::prelude::Vector;

use super::{object_and_goal, Layout, PUCK, PUCK_FRICTION};
use crate::scene::{ObstacleShape, SceneSpec};

/// Wall centre (MetaWorld push-wall).
pub const WALL_CENTER: [f32; 3] = [0.1, 0.75, 0.06];
/// Wall half extents.
pub const WALL_HALF: [f32; 3] = [0.12, 0.01, 0.06];

pub(super) fn scene() -> SceneSpec {
    SceneSpec {
        object: PUCK,
        object_friction: PUCK_FRICTION,
        object_damping: (0.0, 0.0),
        obstacle: Some(ObstacleShape::Wall {
            center: WALL_CENTER,
            half: WALL_HALF,
        }),
        goal_net: false,
        bumps: 0,
    }
}

pub(super) fn sample(rng: &mut impl Rng) -> Layout {
    let (object, goal) =
        object_and_goal(rng, (-0.05, 0.05), (0.6, 0.65), (-0.05, 0.05), (0.85, 0.9), 0.02);
    Layout {
        object,
        goal,
        obstacle: Some(Vector::from(WALL_CENTER)),
        bumps: Vec::new(),
        friction: PUCK_FRICTION,
    }
}
