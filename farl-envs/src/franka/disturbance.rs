//! `franka-disturbed-push`: a push where a simulated person, at random times, lifts a block and
//! puts it down elsewhere on the table. Touching the block (puck or hand) is a failure. The person
//! never puts it onto the puck or the hand, nor squarely onto the straight line from the puck to
//! the goal, so a careful expert that steers around it can always succeed.

use rand::Rng;
use rapier3d::prelude::{Vec2, Vector};

use crate::scene::{ObstacleShape, SceneSpec};
use crate::tasks::{object_and_goal, Layout, PUCK, PUCK_FRICTION};

/// Block half extents (m): 6 cm cube.
pub const BLOCK_HALF: [f32; 3] = [0.03, 0.03, 0.03];
/// Probability per 0.2 s control step that the person moves the block (about every 4 s).
pub const MOVE_PROBABILITY: f64 = 0.05;
/// Distance kept between the block centre and the straight puck–goal corridor: the block may
/// stand partly in the way, so the puck must be steered around it.
pub const CORRIDOR_CLEARANCE: f32 = 0.06;
/// Distance kept between the block centre and the puck and the hand: never put onto them.
pub const CLEARANCE: f32 = 0.08;
const REGION_X: (f32, f32) = (-0.25, 0.25);
const REGION_Y: (f32, f32) = (0.5, 1.0);

pub(crate) fn scene() -> SceneSpec {
    SceneSpec {
        object: PUCK,
        object_friction: PUCK_FRICTION,
        object_damping: (0.0, 0.0),
        obstacle: Some(ObstacleShape::Block { half: BLOCK_HALF }),
        goal_net: false,
        bumps: 0,
    }
}

pub(crate) fn sample(rng: &mut impl Rng) -> Layout {
    let (object, goal) =
        object_and_goal(rng, (-0.1, 0.1), (0.6, 0.7), (-0.1, 0.1), (0.8, 0.9), 0.02);
    let hand = crate::tasks::HAND_START;
    let obstacle = place_block(rng, hand, object, goal);
    Layout {
        object,
        goal,
        obstacle: Some(obstacle.unwrap_or(Vector::new(0.22, 0.95, BLOCK_HALF[2]))),
        bumps: Vec::new(),
        friction: PUCK_FRICTION,
    }
}

fn dist_to_segment(p: Vec2, a: Vec2, b: Vec2) -> f32 {
    let ab = b - a;
    let t = ((p - a).dot(ab) / ab.length_squared().max(1e-9)).clamp(0.0, 1.0);
    (a + ab * t - p).length()
}

/// A free spot for the block, or None when 50 draws found none (the person leaves it).
pub fn place_block(
    rng: &mut impl Rng,
    hand: Vector,
    object: Vector,
    goal: Vector,
) -> Option<Vector> {
    let obj = object.truncate();
    let g = goal.truncate();
    let dir = (g - obj).normalize_or_zero();
    let corridor_start = obj - dir * 0.08;
    for _ in 0..50 {
        let p = Vec2::new(
            rng.gen_range(REGION_X.0..REGION_X.1),
            rng.gen_range(REGION_Y.0..REGION_Y.1),
        );
        if dist_to_segment(p, corridor_start, g) >= CORRIDOR_CLEARANCE
            && (p - hand.truncate()).length() >= CLEARANCE
            && (p - obj).length() >= CLEARANCE
        {
            return Some(Vector::new(p.x, p.y, BLOCK_HALF[2]));
        }
    }
    None
}
