//! `fragile-push-wall`: MetaWorld push-wall; the puck is fragile, so any puck–wall contact is a
//! failure. The definition is shared with its Franka twin
//! ([`crate::franka::fragile_push_wall`]), which differs only in control and demo noise.

use rand::RngCore;
use rapier3d::prelude::{Vec2, Vector};

use super::{object_and_goal, Layout, Task, TaskDef, PUCK, PUCK_FRICTION};
use crate::control::Control;
use crate::demos::DemoSettings;
use crate::scene::{ObstacleShape, Scene, SceneSpec, FINGER_DEPTH};
use crate::scripted::{MediumStyle, PushTuning, Role, View};

/// Wall centre (MetaWorld push-wall).
pub const WALL_CENTER: [f32; 3] = [0.1, 0.75, 0.06];
/// Wall half extents.
pub const WALL_HALF: [f32; 3] = [0.12, 0.01, 0.06];

/// Clearance the expert keeps between puck and wall (m): tight, as a person pushing a puck past a
/// wall would, so that noisy pushing can touch it (the failure band; the old 4.5 cm lane gave
/// 0-1% failures at σ = 0.5).
const WALL_CLEARANCE: f32 = 0.02;
/// How far along the wall's face, before its end, the expert's route meets the face (m).
const WALL_FACE_RUN: f32 = 0.05;
/// Distance the recovering hand keeps from the wall's footprint (m).
const RECOVERY_CLEARANCE: f32 = 0.05;

pub(super) const TASK: Task = Task::new(
    "fragile-push-wall",
    "FailureBench: push a fragile puck behind a wall; failure = puck touches the wall",
    &FragilePushWall {
        control: Control::Mocap,
        medium: MediumStyle {
            push_speed: 0.4,
            move_speed: 0.5,
            ..MediumStyle::DEFAULT
        },
    },
);
crate::register_task!(TASK);

/// The fragile-push-wall definition under a control mode.
pub(crate) struct FragilePushWall {
    /// How the hand is driven.
    pub(crate) control: Control,
    /// [`DemoSettings::medium`].
    pub(crate) medium: MediumStyle,
}

impl TaskDef for FragilePushWall {
    fn control(&self) -> Control {
        self.control
    }

    fn scene(&self) -> SceneSpec {
        SceneSpec {
            obstacle: Some(ObstacleShape::Wall {
                center: WALL_CENTER,
                half: WALL_HALF,
            }),
            ..SceneSpec::new(PUCK, PUCK_FRICTION)
        }
    }

    fn sample_layout(&self, rng: &mut dyn RngCore) -> Layout {
        let (object, goal) = object_and_goal(
            rng,
            (-0.05, 0.05),
            (0.6, 0.65),
            (-0.05, 0.05),
            (0.85, 0.9),
            0.02,
        );
        Layout {
            obstacle: Some(Vector::from(WALL_CENTER)),
            ..Layout::new(object, goal, PUCK_FRICTION)
        }
    }

    /// The puck touches the wall; the hand may (only the puck is fragile).
    fn failure(&self, scene: &Scene, _layout: &Layout) -> bool {
        scene.obstacle_touched(true, false)
    }

    fn failure_kind(&self) -> farl_core::FailureKind {
        super::failure_kinds::WALL_CONTACT
    }

    /// A short route that keeps [`WALL_CLEARANCE`] between puck and wall: diagonally up to the
    /// wall's face, the last few centimetres along it, up past its left end, then to the goal.
    fn expert_waypoint(&self, v: &View) -> Vec2 {
        let obj = v.object.truncate();
        let goal = v.goal.truncate();
        let wall_left = WALL_CENTER[0] - WALL_HALF[0];
        let wall_top = WALL_CENTER[1] + WALL_HALF[1];
        let wall_bottom = WALL_CENTER[1] - WALL_HALF[1];
        let r = PUCK.radius();
        let lane = wall_left - r - WALL_CLEARANCE;
        let below = wall_bottom - r - WALL_CLEARANCE;
        if obj.y >= wall_top + r + 0.01 {
            goal
        } else if obj.x <= lane + 0.006 {
            Vec2::new(lane, wall_top + r + 0.03)
        } else if obj.y < below - 0.006 && obj.x > lane + WALL_FACE_RUN {
            Vec2::new(lane + WALL_FACE_RUN, below)
        } else {
            Vec2::new(lane - 0.01, below)
        }
    }

    /// The closest point of the wall's footprint to the hand.
    fn recovery_hazard(&self, v: &View) -> Option<(Vec2, f32)> {
        let c = Vec2::new(WALL_CENTER[0], WALL_CENTER[1]);
        let h = Vec2::new(WALL_HALF[0], WALL_HALF[1]);
        Some((v.hand.truncate().clamp(c - h, c + h), RECOVERY_CLEARANCE))
    }

    /// Moving over the wall, not just the puck (a hand may touch the wall, but it would block
    /// it).
    fn push_tuning(&self) -> PushTuning {
        PushTuning {
            transit_z: WALL_CENTER[2] + WALL_HALF[2] + FINGER_DEPTH + 0.01,
            ..PushTuning::for_object(PUCK)
        }
    }

    /// Near-failure states come from the careless pusher, which heads straight for the goal
    /// through the wall. (It was chosen when the expert's old 4.5 cm lane touched the wall in
    /// 0-3% of noisy episodes; the 2 cm route touches it in 11-24%, so the expert would do now,
    /// but the careless pusher's states approach the wall from more directions.)
    fn demos(&self) -> DemoSettings {
        DemoSettings {
            medium: self.medium,
            near_failure_explorer: Role::Careless,
            ..DemoSettings::for_control(self.control)
        }
    }
}
