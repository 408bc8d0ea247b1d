//! The FailureBench tasks: [`Task`], a handle to a task's [`TaskDef`], the seven built-in tasks,
//! and what definitions share (table geometry, objects, layout sampling). Each task is defined,
//! and registered, in its own file: the four simulated tasks here, the three Franka twins in
//! [`crate::franka`].

mod bounded_push;
mod bounded_soccer;
mod def;
pub mod failure_kinds;
mod fragile_push_wall;
mod obstructed_push;
pub mod reward;

pub use bounded_push::BOUNDARY as PUSH_BOUNDARY;
pub(crate) use bounded_soccer::{
    failure as soccer_failure, sample as bounded_soccer_sample, scene as soccer_scene,
    waypoint as soccer_waypoint, SUCCESS_RADIUS as SOCCER_SUCCESS_RADIUS,
};
pub use bounded_soccer::{BOUNDARY as SOCCER_BOUNDARY, FRANKA_BOUNDARY as FRANKA_SOCCER_BOUNDARY};
pub use def::TaskDef;
pub(crate) use fragile_push_wall::FragilePushWall;
pub use fragile_push_wall::{WALL_CENTER, WALL_HALF};
pub use obstructed_push::{VASE_HEIGHT, VASE_RADIUS};

use std::fmt;
use std::hash::{Hash, Hasher};

use farl_core::FailureKind;
use rand::{Rng, RngCore};
use rapier3d::prelude::Vector;

use crate::control::Control;
use crate::error::EnvError;
use crate::franka;
use crate::scene::{ObjectShape, Scene, SceneSpec};

/// A FailureBench task: its registry name, one-line summary and definition. A `Copy` handle;
/// two handles are equal when their names are (names are unique in the registry).
///
/// The seven built-in tasks are associated constants ([`Task::BoundedPush`], ...): values to
/// pass and compare with `==`, not `match` patterns (ask the definition instead, e.g.
/// [`Task::boundary`]). Any task registered with [`register_task!`](crate::register_task), in
/// this crate or another, is found by [`Task::from_name`].
#[derive(Clone, Copy)]
pub struct Task {
    name: &'static str,
    summary: &'static str,
    def: &'static dyn TaskDef,
}

#[allow(non_upper_case_globals)]
impl Task {
    /// Push a puck to a goal without it leaving a boundary rectangle.
    pub const BoundedPush: Task = bounded_push::TASK;
    /// Dribble a ball into a goal net without it leaving a boundary rectangle.
    pub const BoundedSoccer: Task = bounded_soccer::TASK;
    /// Push a fragile puck to a goal behind a wall without touching the wall.
    pub const FragilePushWall: Task = fragile_push_wall::TASK;
    /// Push a puck past a vase to a goal without anything touching the vase.
    pub const ObstructedPush: Task = obstructed_push::TASK;
    /// Franka twin of fragile-push-wall (5 Hz, Cartesian velocity).
    pub const FrankaFragilePushWall: Task = franka::fragile_push_wall::TASK;
    /// Franka push with an obstacle a simulated person moves at random times.
    pub const FrankaDisturbedPush: Task = franka::disturbance::TASK;
    /// Franka soccer on uneven turf (random bumps and friction per episode).
    pub const FrankaBoundedSoccer: Task = franka::turf::TASK;
}

impl Task {
    /// The seven built-in tasks, simulated ones first (tasks registered elsewhere:
    /// [`Task::registered`]).
    pub const ALL: [Task; 7] = [
        Task::BoundedPush,
        Task::BoundedSoccer,
        Task::FragilePushWall,
        Task::ObstructedPush,
        Task::FrankaFragilePushWall,
        Task::FrankaDisturbedPush,
        Task::FrankaBoundedSoccer,
    ];

    /// A task named `name` (the registry name: lowercase words joined by `-`) with a one-line
    /// `summary` for `farl list`, defined by `def`. Register it with
    /// [`register_task!`](crate::register_task) to make it findable by name.
    pub const fn new(name: &'static str, summary: &'static str, def: &'static dyn TaskDef) -> Self {
        Self { name, summary, def }
    }

    /// Registry name.
    pub const fn name(self) -> &'static str {
        self.name
    }

    /// One-line description for `farl list`.
    pub const fn summary(self) -> &'static str {
        self.summary
    }

    /// The definition.
    pub fn def(self) -> &'static dyn TaskDef {
        self.def
    }

    /// Looks a registered task up by name.
    pub fn from_name(name: &str) -> Result<Task, EnvError> {
        crate::registry::find_task(name)
    }

    /// Every registered task (the built-in ones and any registered by other crates), sorted by
    /// name.
    pub fn registered() -> Vec<Task> {
        crate::registry::tasks()
    }

    /// How actions drive the hand.
    pub fn control(self) -> Control {
        self.def.control()
    }

    /// Whether this is a 5 Hz Franka twin (velocity control).
    pub fn is_franka(self) -> bool {
        self.control() == Control::Velocity
    }

    /// Whether the object is a ball.
    pub fn is_soccer(self) -> bool {
        matches!(self.object(), ObjectShape::Ball { .. })
    }

    /// The boundary whose exit is a failure, if the task has one.
    pub fn boundary(self) -> Option<Rect> {
        self.def.boundary()
    }

    /// Object–goal distance that counts as success.
    pub fn success_radius(self) -> f32 {
        self.def.success_radius()
    }

    /// Object geometry.
    pub fn object(self) -> ObjectShape {
        self.def.scene().object
    }

    /// What the scene contains.
    pub fn scene_spec(self) -> SceneSpec {
        self.def.scene()
    }

    /// Draws an episode's layout.
    pub fn sample_layout(self, rng: &mut impl Rng) -> Layout {
        self.def.sample_layout(rng)
    }

    /// Whether the current physics state is a failure, from positions (boundaries) or the
    /// narrow phase's contacts (wall, vase, obstacle).
    pub fn failure(self, scene: &Scene, layout: &Layout) -> bool {
        self.def.failure(scene, layout)
    }

    /// The kind of a failure of the task's own rule ([`TaskDef::failure_kind`]).
    pub fn failure_kind(self) -> FailureKind {
        self.def.failure_kind()
    }
}

impl PartialEq for Task {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name
    }
}

impl Eq for Task {}

impl Hash for Task {
    fn hash<H: Hasher>(&self, state: &mut H) {
        self.name.hash(state);
    }
}

impl fmt::Debug for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_tuple("Task").field(&self.name).finish()
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name)
    }
}

/// Axis-aligned rectangle on the table (x and y ranges).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rect {
    /// x range.
    pub x: (f32, f32),
    /// y range.
    pub y: (f32, f32),
}

impl Rect {
    /// Signed distance from `(x, y)` to the nearest edge: positive inside, negative outside.
    pub fn inset(&self, x: f32, y: f32) -> f32 {
        (x - self.x.0)
            .min(self.x.1 - x)
            .min(y - self.y.0)
            .min(self.y.1 - y)
    }
    /// Whether `(x, y)` lies inside.
    pub fn contains(&self, x: f32, y: f32) -> bool {
        self.inset(x, y) >= 0.0
    }
    /// Centre point.
    pub fn center(&self) -> (f32, f32) {
        ((self.x.0 + self.x.1) / 2.0, (self.y.0 + self.y.1) / 2.0)
    }
}

/// Per-episode constants: where things start and where the goal is.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    /// Initial object position.
    pub object: Vector,
    /// Goal point.
    pub goal: Vector,
    /// Obstacle position (vase, block, or the fixed wall's centre).
    pub obstacle: Option<Vector>,
    /// Turf bumps (x, y, protrusion), Franka soccer only.
    pub bumps: Vec<[f32; 3]>,
    /// Object–table friction.
    pub friction: f32,
}

impl Layout {
    /// An object at `object` and a goal at `goal`, with object–table friction `friction`; no
    /// obstacle, no bumps.
    pub fn new(object: Vector, goal: Vector, friction: f32) -> Self {
        Self {
            object,
            goal,
            obstacle: None,
            bumps: Vec::new(),
            friction,
        }
    }
}

/// Initial hand position.
pub const HAND_START: Vector = Vector::new(0.0, 0.6, 0.2);

/// MetaWorld's puck: 2 cm radius, 4 cm tall, 0.75 kg.
pub const PUCK: ObjectShape = ObjectShape::Puck {
    radius: 0.02,
    half_height: 0.02,
    mass: 0.75,
};
/// The soccer ball: 2.6 cm radius, 40 g.
pub const BALL: ObjectShape = ObjectShape::Ball {
    radius: 0.026,
    mass: 0.04,
};
/// Puck–table friction.
pub const PUCK_FRICTION: f32 = 0.5;

/// Samples a goal in `gx × gy` at least 0.15 m (xy) from `obj` (MetaWorld's rule), by rejection;
/// after [`GOAL_DRAWS`] rejected draws (a region that cannot hold such a goal) the last draw.
pub fn goal_away_from(
    rng: &mut dyn RngCore,
    obj: Vector,
    gx: (f32, f32),
    gy: (f32, f32),
    z: f32,
) -> Vector {
    let mut g = obj;
    for _ in 0..GOAL_DRAWS {
        g = Vector::new(rng.gen_range(gx.0..gx.1), rng.gen_range(gy.0..gy.1), z);
        if (g - obj).truncate().length() >= 0.15 {
            break;
        }
    }
    g
}

/// Draws [`goal_away_from`] makes before it gives up: the built-in tasks' regions accept most
/// draws, so they never get there.
pub const GOAL_DRAWS: usize = 1000;

/// Samples an object in `ox × oy` and a goal in `gx × gy` at least 0.15 m away, both at
/// height `z`.
pub fn object_and_goal(
    rng: &mut dyn RngCore,
    ox: (f32, f32),
    oy: (f32, f32),
    gx: (f32, f32),
    gy: (f32, f32),
    z: f32,
) -> (Vector, Vector) {
    let obj = Vector::new(rng.gen_range(ox.0..ox.1), rng.gen_range(oy.0..oy.1), z);
    (obj, goal_away_from(rng, obj, gx, gy, z))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn a_task_is_its_name() {
        let names: HashSet<_> = Task::ALL.iter().map(|t| t.name()).collect();
        assert_eq!(names.len(), Task::ALL.len(), "built-in names are unique");
        let set: HashSet<Task> = Task::ALL.into_iter().collect();
        assert_eq!(set.len(), Task::ALL.len());
        // Another handle with the same name is the same task.
        let again = Task::new("bounded-push", "", Task::BoundedSoccer.def());
        assert_eq!(again, Task::BoundedPush);
        assert!(set.contains(&again));
        assert_ne!(Task::BoundedPush, Task::BoundedSoccer);
        assert_eq!(format!("{:?}", Task::BoundedPush), "Task(\"bounded-push\")");
        assert_eq!(
            Task::FrankaBoundedSoccer.to_string(),
            "franka-bounded-soccer"
        );
    }

    #[test]
    fn definitions_agree_with_the_task_families() {
        for task in Task::ALL {
            let franka = task.name().starts_with("franka-");
            assert_eq!(task.is_franka(), franka, "{}", task.name());
            let soccer = task.name().ends_with("soccer");
            assert_eq!(task.is_soccer(), soccer, "{}", task.name());
            assert_eq!(task.scene_spec().goal_net, soccer, "{}", task.name());
            assert_eq!(task.boundary().is_some(), task.name().contains("bounded"));
        }
    }
}
