//! `franka-disturbed-push`: a push where a simulated person, at random times, lifts a block and
//! puts it down elsewhere on the table. Touching the block (puck or hand) is a failure. The person
//! never puts it onto the puck or the hand, nor squarely onto the straight line from the puck to
//! the goal, so a careful expert that steers around it can always succeed.

use rand::{Rng, RngCore};
use rapier3d::prelude::{Vec2, Vector};

use crate::control::Control;
use crate::scene::{ObstacleShape, Scene, SceneSpec};
use crate::scripted::{around, PushTuning, View};
use crate::tasks::{object_and_goal, Layout, Task, TaskDef, HAND_START, PUCK, PUCK_FRICTION};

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

/// Path radius around the block along which the expert steers the puck (half diagonal 4.2 cm
/// + puck + margin).
const BLOCK_PATH_RADIUS: f32 = 0.1;
/// The puck goes straight for the goal once that line passes the block centre by this much.
const BLOCK_LINE_CLEARANCE: f32 = 0.08;
/// Hand-centre clearance the scripted hand keeps from the block centre (m): its half diagonal
/// plus a margin.
const HAND_CLEARANCE: f32 = 0.042 + 0.035;
/// Distance the recovering hand keeps from the block centre (m).
const RECOVERY_CLEARANCE: f32 = 0.1;

pub(crate) const TASK: Task = Task::new(
    "franka-disturbed-push",
    "Franka twin (5 Hz velocity): push while a person moves an obstacle",
    &DisturbedPush,
);
crate::register_task!(TASK);

/// The `franka-disturbed-push` definition.
struct DisturbedPush;

impl TaskDef for DisturbedPush {
    fn control(&self) -> Control {
        Control::Velocity
    }

    fn scene(&self) -> SceneSpec {
        SceneSpec {
            obstacle: Some(ObstacleShape::Block { half: BLOCK_HALF }),
            ..SceneSpec::new(PUCK, PUCK_FRICTION)
        }
    }

    fn sample_layout(&self, rng: &mut dyn RngCore) -> Layout {
        let (object, goal) =
            object_and_goal(rng, (-0.1, 0.1), (0.6, 0.7), (-0.1, 0.1), (0.8, 0.9), 0.02);
        let obstacle = place_block(rng, HAND_START, object, goal);
        Layout {
            obstacle: Some(obstacle.unwrap_or(Vector::new(0.22, 0.95, BLOCK_HALF[2]))),
            ..Layout::new(object, goal, PUCK_FRICTION)
        }
    }

    /// Anything (puck, palm, a finger) touches the block.
    fn failure(&self, scene: &Scene, _layout: &Layout) -> bool {
        scene.obstacle_touched(true, true)
    }

    fn failure_kind(&self) -> farl_core::FailureKind {
        crate::tasks::failure_kinds::BLOCK_CONTACT
    }

    /// With [`MOVE_PROBABILITY`], the person puts the block down at a free spot.
    fn disturb(&self, scene: &mut Scene, layout: &Layout, rng: &mut dyn RngCore) {
        if rng.gen_bool(MOVE_PROBABILITY) {
            let hand = scene.hand_position();
            let obj = scene.object_pose().translation;
            if let Some(at) = place_block(rng, hand, obj, layout.goal) {
                scene.move_obstacle(at);
            }
        }
    }

    /// Round the block the shorter way, then straight to the goal.
    fn expert_waypoint(&self, v: &View) -> Vec2 {
        let goal = v.goal.truncate();
        let Some(block) = v.obstacle else { return goal };
        around(
            v.object.truncate(),
            goal,
            block.truncate(),
            BLOCK_PATH_RADIUS,
            BLOCK_LINE_CLEARANCE,
        )
    }

    fn recovery_hazard(&self, v: &View) -> Option<(Vec2, f32)> {
        v.obstacle.map(|o| (o.truncate(), RECOVERY_CLEARANCE))
    }

    fn push_tuning(&self) -> PushTuning {
        PushTuning {
            hand_clearance: Some(HAND_CLEARANCE),
            ..PushTuning::for_object(PUCK)
        }
    }
}

fn dist_to_segment(p: Vec2, a: Vec2, b: Vec2) -> f32 {
    let ab = b - a;
    let t = ((p - a).dot(ab) / ab.length_squared().max(1e-9)).clamp(0.0, 1.0);
    (a + ab * t - p).length()
}

/// A free spot for the block, or None when 50 draws found none (the person leaves it).
pub fn place_block(
    rng: &mut (impl Rng + ?Sized),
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
