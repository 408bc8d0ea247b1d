//! [`TaskDef`]: everything that makes one FailureBench task what it is. The env, the scripted
//! policies, demonstration collection, the expert reference and the renderer read a task only
//! through this trait, so a new task is one type implementing it plus one
//! [`register_task!`](crate::register_task) call.

use farl_core::{FailureKind, Policy};
use rand::RngCore;
use rapier3d::prelude::{Vec2, Vector};

use super::reward::{push_reward, RewardMargins};
use super::{Layout, Rect, Task};
use crate::control::Control;
use crate::demos::DemoSettings;
use crate::scene::{Scene, SceneSpec};
use crate::scripted::{self, PushTuning, Role, View};

/// The definition of a task: scene, per-episode randomisation, failure rule, reward and success,
/// scripted policies and demonstration settings.
///
/// Only [`scene`](TaskDef::scene), [`sample_layout`](TaskDef::sample_layout) and
/// [`failure`](TaskDef::failure) are required; the rest default to a simulated (80 Hz mocap)
/// push task scored by MetaWorld's push reward and solved by the scripted push controller aimed
/// straight at the goal.
///
/// ```
/// use farl_envs::scene::{Scene, SceneSpec};
/// use farl_envs::tasks::{object_and_goal, Layout, Rect, PUCK, PUCK_FRICTION};
/// use farl_envs::{Task, TaskDef};
///
/// /// Push a puck to a goal; failure = the puck leaves a wide rectangle.
/// struct WidePush;
/// const WIDE: Rect = Rect { x: (-0.2, 0.2), y: (0.5, 0.95) };
///
/// impl TaskDef for WidePush {
///     fn scene(&self) -> SceneSpec {
///         SceneSpec::new(PUCK, PUCK_FRICTION)
///     }
///     fn sample_layout(&self, rng: &mut dyn rand::RngCore) -> Layout {
///         let (object, goal) =
///             object_and_goal(rng, (-0.1, 0.1), (0.6, 0.7), (-0.1, 0.1), (0.8, 0.9), 0.02);
///         Layout::new(object, goal, PUCK_FRICTION)
///     }
///     fn failure(&self, scene: &Scene, _layout: &Layout) -> bool {
///         let p = scene.object_pose().translation;
///         !WIDE.contains(p.x, p.y)
///     }
///     fn boundary(&self) -> Option<Rect> {
///         Some(WIDE)
///     }
/// }
///
/// const WIDE_PUSH: Task = Task::new("wide-push", "push a puck; failure = it leaves", &WidePush);
/// farl_envs::register_task!(WIDE_PUSH);
/// # fn main() { assert_eq!(Task::from_name("wide-push").unwrap(), WIDE_PUSH); }
/// ```
pub trait TaskDef: Send + Sync + 'static {
    /// How actions drive the hand; default [`Control::Mocap`].
    fn control(&self) -> Control {
        Control::Mocap
    }

    /// What the scene contains (built once per env).
    fn scene(&self) -> SceneSpec;

    /// Draws an episode's layout from the episode's RNG.
    fn sample_layout(&self, rng: &mut dyn RngCore) -> Layout;

    /// Whether the current physics state is a failure of the task's own rule; checked after
    /// every physics step. The env checks the object leaving the table
    /// ([`FailureKind::OFF_TABLE`]) by itself, in every task, after this rule.
    fn failure(&self, scene: &Scene, layout: &Layout) -> bool;

    /// The kind a [`failure`](TaskDef::failure) of this task is reported as
    /// ([`StepResult::failure`](farl_core::StepResult::failure)); default
    /// [`FailureKind::CONSTRAINT`]. The built-in tasks' kinds are in
    /// [`failure_kinds`](crate::tasks::failure_kinds).
    fn failure_kind(&self) -> FailureKind {
        FailureKind::CONSTRAINT
    }

    /// The rectangle whose exit is a failure, where the task has one (the renderer draws it and
    /// the scripted recovery pulls the object back from it); default none.
    fn boundary(&self) -> Option<Rect> {
        None
    }

    /// Object–goal distance (xy, m) that counts as success; default 0.05 (a puck's).
    fn success_radius(&self) -> f32 {
        0.05
    }

    /// Reward of a control step and whether the state is a success; default MetaWorld's shaped
    /// push reward with [`success_radius`](TaskDef::success_radius).
    fn reward(
        &self,
        hand: Vector,
        object: Vector,
        goal: Vector,
        margins: RewardMargins,
    ) -> (f32, bool) {
        push_reward(hand, object, goal, margins, self.success_radius())
    }

    /// What happens to the scene by itself once per control step, before the physics runs (a
    /// person moving the block), drawing from the episode's RNG; default nothing.
    fn disturb(&self, _scene: &mut Scene, _layout: &Layout, _rng: &mut dyn RngCore) {}

    /// Where the scripted expert pushes the object next (xy); default straight at the goal.
    fn expert_waypoint(&self, view: &View) -> Vec2 {
        view.goal.truncate()
    }

    /// A point of a fragile obstacle the scripted recovery moves the hand away from, and the
    /// distance it keeps from it (m); default none.
    fn recovery_hazard(&self, _view: &View) -> Option<(Vec2, f32)> {
        None
    }

    /// How the scripted push controller behaves here; default
    /// [`PushTuning::for_object`] of the scene's object.
    fn push_tuning(&self) -> PushTuning {
        PushTuning::for_object(self.scene().object)
    }

    /// The scripted expert (the normalisation reference); default the push controller following
    /// [`expert_waypoint`](TaskDef::expert_waypoint). `task` is the handle of this definition.
    fn expert(&self, task: Task) -> Box<dyn Policy> {
        Box::new(scripted::Scripted::new(task, Role::Expert))
    }

    /// The scripted medium policy, the source of task demos; default the push controller
    /// following [`expert_waypoint`](TaskDef::expert_waypoint) in the style of
    /// [`DemoSettings::medium`](crate::demos::DemoSettings::medium).
    fn medium(&self, task: Task) -> Box<dyn Policy> {
        Box::new(scripted::Scripted::new(task, Role::Medium))
    }

    /// The scripted recovery; default the push controller's recovery (retreat from the object
    /// and [`recovery_hazard`](TaskDef::recovery_hazard), pull the object back from the
    /// [`boundary`](TaskDef::boundary)).
    fn recovery(&self, task: Task) -> Box<dyn Policy> {
        Box::new(scripted::Scripted::new(task, Role::Recovery))
    }

    /// Demonstration settings; default [`DemoSettings::for_control`] of
    /// [`control`](TaskDef::control).
    fn demos(&self) -> DemoSettings {
        DemoSettings::for_control(self.control())
    }
}
