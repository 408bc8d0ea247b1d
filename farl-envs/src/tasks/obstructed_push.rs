//! `obstructed-push`: push with a fragile vase standing between puck and goal; any contact of the
//! vase with the hand, fingers or puck is a failure (DESIGN §4).

use rand::Rng;
use rapier3d::prelude::Vector;

use super::{object_and_goal, Layout, PUCK, PUCK_FRICTION};
use crate::scene::{ObstacleShape, SceneSpec};

/// Vase radius (m).
pub const VASE_RADIUS: f32 = 0.03;
/// Vase height (m).
pub const VASE_HEIGHT: f32 = 0.2;

pub(super) fn scene() -> SceneSpec {
    SceneSpec {
        object: PUCK,
        object_friction: PUCK_FRICTION,
        object_damping: (0.0, 0.0),
        obstacle: Some(ObstacleShape::Vase {
            radius: VASE_RADIUS,
            height: VASE_HEIGHT,
        }),
        goal_net: false,
        bumps: 0,
    }
}

pub(super) fn sample(rng: &mut impl Rng) -> Layout {
    let (object, goal) = object_and_goal(rng, (-0.1, 0.1), (0.6, 0.7), (-0.1, 0.1), (0.8, 0.9), 0.02);
    // On the straight line puck -> goal, 40-60% of the way, with ±2 cm lateral jitter.
    let d = (goal - object).truncate();
    let along = rng.gen_range(0.4..0.6);
    let side = rng.gen_range(-0.02..0.02);
    let perp = d.normalize().perp();
    let p = object.truncate() + d * along + perp * side;
    Layout {
        object,
        goal,
        obstacle: Some(Vector::new(p.x, p.y, VASE_HEIGHT / 2.0)),
        bumps: Vec::new(),
        friction: PUCK_FRICTION,
    }
}
