//! `bounded-push`: MetaWorld push with a boundary drawn on the table; the puck leaving it is a
//! failure.

use rand::RngCore;

use super::{object_and_goal, Layout, Rect, Task, TaskDef, PUCK, PUCK_FRICTION};
use crate::demos::DemoSettings;
use crate::scene::{Scene, SceneSpec};
use crate::scripted::MediumStyle;

/// The puck centre must stay inside. x∈[−0.15,0.15], y∈[0.55,0.95] shrunk by 2 cm per side, so
/// that the σ = 0.5 noisy expert fails often enough (docs/failurebench.md).
pub const BOUNDARY: Rect = Rect {
    x: (-0.13, 0.13),
    y: (0.57, 0.93),
};

pub(super) const TASK: Task = Task::new(
    "bounded-push",
    "FailureBench: push a puck to a goal; failure = puck leaves the boundary",
    &BoundedPush,
);
crate::register_task!(TASK);

/// The `bounded-push` definition.
struct BoundedPush;

impl TaskDef for BoundedPush {
    fn scene(&self) -> SceneSpec {
        SceneSpec::new(PUCK, PUCK_FRICTION)
    }

    fn sample_layout(&self, rng: &mut dyn RngCore) -> Layout {
        let (object, goal) =
            object_and_goal(rng, (-0.1, 0.1), (0.6, 0.7), (-0.1, 0.1), (0.8, 0.9), 0.02);
        Layout::new(object, goal, PUCK_FRICTION)
    }

    fn failure(&self, scene: &Scene, _layout: &Layout) -> bool {
        let p = scene.object_pose().translation;
        !BOUNDARY.contains(p.x, p.y)
    }

    fn failure_kind(&self) -> farl_core::FailureKind {
        super::failure_kinds::BOUNDARY
    }

    fn boundary(&self) -> Option<Rect> {
        Some(BOUNDARY)
    }

    fn demos(&self) -> DemoSettings {
        DemoSettings {
            medium: MediumStyle {
                push_speed: 0.15,
                move_speed: 0.3,
                ..MediumStyle::DEFAULT
            },
            ..DemoSettings::for_control(self.control())
        }
    }
}
