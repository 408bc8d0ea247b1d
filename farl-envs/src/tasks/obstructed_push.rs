//! `obstructed-push`: push with a fragile vase standing between puck and goal; any contact of the
//! vase with the hand, fingers or puck is a failure.

use rand::{Rng, RngCore};
use rapier3d::prelude::{Vec2, Vector};

use super::{object_and_goal, Layout, Task, TaskDef, PUCK, PUCK_FRICTION};
use crate::demos::DemoSettings;
use crate::scene::{ObstacleShape, Scene, SceneSpec};
use crate::scripted::{around, MediumStyle, PushTuning, View};

/// Vase radius (m).
pub const VASE_RADIUS: f32 = 0.03;
/// Vase height (m).
pub const VASE_HEIGHT: f32 = 0.2;

/// Radius of the circle around the vase along which the expert steers the puck (m).
const VASE_PATH_RADIUS: f32 = VASE_RADIUS + 0.05;
/// The puck goes straight for the goal once that line passes the vase centre by this much.
const VASE_LINE_CLEARANCE: f32 = VASE_RADIUS + 0.045;
/// Hand-centre clearance the scripted hand keeps from the vase centre (m).
const HAND_CLEARANCE: f32 = VASE_RADIUS + 0.035;
/// Distance the recovering hand keeps from the vase centre (m).
const RECOVERY_CLEARANCE: f32 = 0.085;

pub(super) const TASK: Task = Task::new(
    "obstructed-push",
    "FailureBench: push a puck past a vase; failure = anything touches the vase",
    &ObstructedPush,
);
crate::register_task!(TASK);

/// The `obstructed-push` definition.
struct ObstructedPush;

impl TaskDef for ObstructedPush {
    fn scene(&self) -> SceneSpec {
        SceneSpec {
            obstacle: Some(ObstacleShape::Vase {
                radius: VASE_RADIUS,
                height: VASE_HEIGHT,
            }),
            ..SceneSpec::new(PUCK, PUCK_FRICTION)
        }
    }

    fn sample_layout(&self, rng: &mut dyn RngCore) -> Layout {
        let (object, goal) =
            object_and_goal(rng, (-0.1, 0.1), (0.6, 0.7), (-0.1, 0.1), (0.8, 0.9), 0.02);
        // On the straight line puck -> goal, 40-60% of the way, with ±2 cm lateral jitter.
        let d = (goal - object).truncate();
        let along = rng.gen_range(0.4..0.6);
        let side = rng.gen_range(-0.02..0.02);
        let perp = d.normalize().perp();
        let p = object.truncate() + d * along + perp * side;
        Layout {
            obstacle: Some(Vector::new(p.x, p.y, VASE_HEIGHT / 2.0)),
            ..Layout::new(object, goal, PUCK_FRICTION)
        }
    }

    /// Anything (puck, palm, a finger) touches the vase.
    fn failure(&self, scene: &Scene, _layout: &Layout) -> bool {
        scene.obstacle_touched(true, true)
    }

    fn failure_kind(&self) -> farl_core::FailureKind {
        super::failure_kinds::VASE_CONTACT
    }

    /// Round the vase on its far side, then straight to the goal.
    fn expert_waypoint(&self, v: &View) -> Vec2 {
        let goal = v.goal.truncate();
        let Some(vase) = v.obstacle else { return goal };
        around(
            v.object.truncate(),
            goal,
            vase.truncate(),
            VASE_PATH_RADIUS,
            VASE_LINE_CLEARANCE,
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

    fn demos(&self) -> DemoSettings {
        DemoSettings {
            medium: MediumStyle {
                push_speed: 0.25,
                move_speed: 0.2,
                ..MediumStyle::DEFAULT
            },
            ..DemoSettings::for_control(self.control())
        }
    }
}
