//! `bounded-soccer`: a light ball dribbled into a goal net; leaving the boundary other than into
//! the net is a failure. Its scene, layout, failure rule and expert route are shared with the
//! Franka twin on turf ([`crate::franka::turf`]).

use rand::RngCore;
use rapier3d::prelude::Vec2;

use super::{object_and_goal, Layout, Rect, Task, TaskDef, BALL};
use crate::demos::DemoSettings;
use crate::scene::{in_net, Scene, SceneSpec};
use crate::scripted::{MediumStyle, View};

/// The ball centre must stay inside, or inside the net. Narrower than the Franka twin's
/// [`FRANKA_BOUNDARY`], so that the σ = 0.5 noisy expert loses the ball often enough
/// (docs/failurebench.md).
pub const BOUNDARY: Rect = Rect {
    x: (-0.15, 0.15),
    y: (0.55, 0.98),
};

/// The Franka twin's boundary, x ∈ [-0.18, 0.18], y ∈ [0.5, 0.98]: its 5 Hz expert on bumpy turf
/// already passes within 1.4 cm of it, and a narrower one made the noiseless expert fail.
pub const FRANKA_BOUNDARY: Rect = Rect {
    x: (-0.18, 0.18),
    y: (0.5, 0.98),
};

/// Ball–table friction (sim task); the ball rolls rather than slides.
const BALL_FRICTION: f32 = 0.6;
/// Linear and angular damping standing in for low rolling resistance: a ball rolling at
/// 0.3 m/s comes to rest after roughly 0.1 m.
const BALL_DAMPING: (f32, f32) = (2.0, 2.0);
/// Object–goal distance that counts as a goal: the ball is in the net's mouth.
pub(crate) const SUCCESS_RADIUS: f32 = 0.07;

pub(super) const TASK: Task = Task::new(
    "bounded-soccer",
    "FailureBench: dribble a ball into a goal; failure = ball leaves the boundary",
    &BoundedSoccer,
);
crate::register_task!(TASK);

/// The `bounded-soccer` definition.
struct BoundedSoccer;

impl TaskDef for BoundedSoccer {
    fn scene(&self) -> SceneSpec {
        scene(0)
    }

    fn sample_layout(&self, rng: &mut dyn RngCore) -> Layout {
        sample(rng)
    }

    fn failure(&self, scene: &Scene, layout: &Layout) -> bool {
        failure(BOUNDARY, scene, layout)
    }

    fn failure_kind(&self) -> farl_core::FailureKind {
        super::failure_kinds::BOUNDARY
    }

    fn boundary(&self) -> Option<Rect> {
        Some(BOUNDARY)
    }

    fn success_radius(&self) -> f32 {
        SUCCESS_RADIUS
    }

    fn expert_waypoint(&self, view: &View) -> Vec2 {
        waypoint(view)
    }

    /// Near-failure states 30–50 steps (0.375–0.625 s) before the failure, not the simulated
    /// tasks' 20–40: the ball rolls instead of sliding to a stop, and 20–30 steps before leaving
    /// it is typically rolling out at 0.35 m/s with the hand behind it; the hand (0.8 m/s at
    /// most) cannot get in front before the line. Measured (400 states, k = 10–60, scripted
    /// recovery): avoided 10% at k 10–14, 55–63% at 20–29, 85% at 30–34, 93–100% from 35 on; at
    /// 30–50 the ball is still moving (> 0.1 m/s) in 60–80% of the states, so they are
    /// near-failure states, not states before the kick.
    fn demos(&self) -> DemoSettings {
        DemoSettings {
            medium: MediumStyle {
                push_speed: 0.25,
                move_speed: 0.2,
                ..MediumStyle::DEFAULT
            },
            steps_before_failure: (30, 50),
            ..DemoSettings::for_control(self.control())
        }
    }
}

/// The soccer scene: the ball, its goal net and `bumps` turf bumps.
pub(crate) fn scene(bumps: usize) -> SceneSpec {
    SceneSpec {
        object_damping: BALL_DAMPING,
        goal_net: true,
        bumps,
        ..SceneSpec::new(BALL, BALL_FRICTION)
    }
}

pub(crate) fn sample(rng: &mut dyn RngCore) -> Layout {
    let r = BALL.radius();
    let (object, goal) = object_and_goal(rng, (-0.1, 0.1), (0.6, 0.7), (-0.1, 0.1), (0.8, 0.9), r);
    Layout::new(object, goal, BALL_FRICTION)
}

/// The ball is outside `boundary` and not in the net.
pub(crate) fn failure(boundary: Rect, scene: &Scene, layout: &Layout) -> bool {
    let p = scene.object_pose().translation;
    !boundary.contains(p.x, p.y) && !in_net(p.x, p.y, layout.goal)
}

/// The expert's route: line up in front of the mouth, then roll it straight in, so it does not
/// run along the back of the net and out of the success radius.
pub(crate) fn waypoint(v: &View) -> Vec2 {
    let obj = v.object.truncate();
    let goal = v.goal.truncate();
    if (obj.x - goal.x).abs() > 0.025 && obj.y < goal.y - 0.045 {
        Vec2::new(goal.x, goal.y - 0.06)
    } else {
        goal + Vec2::new(0.0, 0.015)
    }
}
