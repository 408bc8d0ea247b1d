//! `franka-bounded-soccer`: the soccer scene on uneven turf, driven at 5 Hz. Each episode draws
//! bumps (static spheres sunk into the table so a few millimetres stick out) and the ball–turf
//! friction.

use rand::{Rng, RngCore};
use rapier3d::prelude::Vec2;

use crate::control::Control;
use crate::demos::DemoSettings;
use crate::scene::{Scene, SceneSpec};
use crate::scripted::{MediumStyle, PushTuning, View};
use crate::tasks::{
    bounded_soccer_sample, soccer_failure, soccer_scene, soccer_waypoint, Layout, Rect, Task,
    TaskDef, BALL, FRANKA_SOCCER_BOUNDARY,
};

/// Number of bumps per episode.
pub const BUMPS: usize = 8;
/// Bump protrusion range (m).
pub const BUMP_HEIGHT: (f32, f32) = (0.002, 0.006);
/// Ball–turf friction range.
pub const FRICTION: (f32, f32) = (0.4, 0.9);

pub(crate) const TASK: Task = Task::new(
    "franka-bounded-soccer",
    "Franka twin (5 Hz velocity): soccer on uneven turf with a boundary",
    &TurfSoccer,
);
crate::register_task!(TASK);

/// The `franka-bounded-soccer` definition.
struct TurfSoccer;

impl TaskDef for TurfSoccer {
    fn control(&self) -> Control {
        Control::Velocity
    }

    fn scene(&self) -> SceneSpec {
        soccer_scene(BUMPS)
    }

    fn sample_layout(&self, rng: &mut dyn RngCore) -> Layout {
        let mut layout = bounded_soccer_sample(rng);
        layout.friction = rng.gen_range(FRICTION.0..FRICTION.1);
        let ball = layout.object.truncate();
        while layout.bumps.len() < BUMPS {
            let p = Vec2::new(rng.gen_range(-0.2..0.2), rng.gen_range(0.5..1.0));
            let h = rng.gen_range(BUMP_HEIGHT.0..BUMP_HEIGHT.1);
            // Not under the ball's start, so it starts at rest.
            if (p - ball).length() > 0.06 {
                layout.bumps.push([p.x, p.y, h]);
            }
        }
        layout
    }

    fn failure(&self, scene: &Scene, layout: &Layout) -> bool {
        soccer_failure(FRANKA_SOCCER_BOUNDARY, scene, layout)
    }

    fn failure_kind(&self) -> farl_core::FailureKind {
        crate::tasks::failure_kinds::BOUNDARY
    }

    fn boundary(&self) -> Option<Rect> {
        Some(FRANKA_SOCCER_BOUNDARY)
    }

    fn success_radius(&self) -> f32 {
        crate::tasks::SOCCER_SUCCESS_RADIUS
    }

    fn expert_waypoint(&self, view: &View) -> Vec2 {
        soccer_waypoint(view)
    }

    /// The expert stops a ball that is rolling out before it re-approaches it: the 5 Hz twin's
    /// turf bumps launch a dribbled ball sideways.
    fn push_tuning(&self) -> PushTuning {
        PushTuning {
            intercept_first: true,
            ..PushTuning::for_object(BALL)
        }
    }

    fn demos(&self) -> DemoSettings {
        DemoSettings {
            medium: MediumStyle {
                push_speed: 0.4,
                move_speed: 0.2,
                ..MediumStyle::DEFAULT
            },
            ..DemoSettings::for_control(self.control())
        }
    }
}
