//! The FailureBench tasks (DESIGN §4): what each scene contains, how an episode is randomised,
//! the shaped reward, success, and the failure check. One file per task family; the Franka twins
//! reuse the geometry of their simulated base task (see [`crate::franka`]).

mod bounded_push;
mod bounded_soccer;
mod fragile_push_wall;
mod obstructed_push;
pub mod reward;

pub use bounded_push::BOUNDARY as PUSH_BOUNDARY;
pub(crate) use bounded_soccer::sample as bounded_soccer_sample;
pub(crate) use bounded_soccer::{in_net_point, BALL_DAMPING};
pub use bounded_soccer::{BOUNDARY as SOCCER_BOUNDARY, FRANKA_BOUNDARY as FRANKA_SOCCER_BOUNDARY};
pub use fragile_push_wall::{WALL_CENTER, WALL_HALF};
pub use obstructed_push::{VASE_HEIGHT, VASE_RADIUS};

use rand::Rng;
use rapier3d::prelude::Vector;

use crate::error::EnvError;
use crate::franka;
use crate::scene::{ObjectShape, Scene, SceneSpec};

/// The seven tasks: four simulated Sawyer-style tasks and three Franka twins.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Task {
    /// Push a puck to a goal without it leaving a boundary rectangle.
    BoundedPush,
    /// Dribble a ball into a goal net without it leaving a boundary rectangle.
    BoundedSoccer,
    /// Push a fragile puck to a goal behind a wall without touching the wall.
    FragilePushWall,
    /// Push a puck past a vase to a goal without anything touching the vase.
    ObstructedPush,
    /// Franka twin of fragile-push-wall (5 Hz, Cartesian velocity).
    FrankaFragilePushWall,
    /// Franka push with an obstacle a simulated person moves at random times.
    FrankaDisturbedPush,
    /// Franka soccer on uneven turf (random bumps and friction per episode).
    FrankaBoundedSoccer,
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

/// Initial hand position (DESIGN §4).
pub const HAND_START: Vector = Vector::new(0.0, 0.6, 0.2);

pub(crate) const PUCK: ObjectShape = ObjectShape::Puck {
    radius: 0.02,
    half_height: 0.02,
    mass: 0.75,
};
pub(crate) const BALL: ObjectShape = ObjectShape::Ball {
    radius: 0.026,
    mass: 0.04,
};
pub(crate) const PUCK_FRICTION: f32 = 0.5;

impl Task {
    /// Every task, simulated ones first.
    pub const ALL: [Task; 7] = [
        Task::BoundedPush,
        Task::BoundedSoccer,
        Task::FragilePushWall,
        Task::ObstructedPush,
        Task::FrankaFragilePushWall,
        Task::FrankaDisturbedPush,
        Task::FrankaBoundedSoccer,
    ];

    /// Registry name.
    pub const fn name(self) -> &'static str {
        match self {
            Task::BoundedPush => "bounded-push",
            Task::BoundedSoccer => "bounded-soccer",
            Task::FragilePushWall => "fragile-push-wall",
            Task::ObstructedPush => "obstructed-push",
            Task::FrankaFragilePushWall => "franka-fragile-push-wall",
            Task::FrankaDisturbedPush => "franka-disturbed-push",
            Task::FrankaBoundedSoccer => "franka-bounded-soccer",
        }
    }

    /// Looks a task up by registry name.
    pub fn from_name(name: &str) -> Result<Task, EnvError> {
        Task::ALL
            .into_iter()
            .find(|t| t.name() == name)
            .ok_or_else(|| EnvError::UnknownTask {
                name: name.to_string(),
                available: Task::ALL
                    .iter()
                    .map(|t| t.name())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// One-line description for `farl list`.
    pub const fn summary(self) -> &'static str {
        match self {
            Task::BoundedPush => {
                "FailureBench: push a puck to a goal; failure = puck leaves the boundary"
            }
            Task::BoundedSoccer => {
                "FailureBench: dribble a ball into a goal; failure = ball leaves the boundary"
            }
            Task::FragilePushWall => {
                "FailureBench: push a fragile puck behind a wall; failure = puck touches the wall"
            }
            Task::ObstructedPush => {
                "FailureBench: push a puck past a vase; failure = anything touches the vase"
            }
            Task::FrankaFragilePushWall => {
                "Franka twin (5 Hz velocity): fragile push behind a wall"
            }
            Task::FrankaDisturbedPush => {
                "Franka twin (5 Hz velocity): push while a person moves an obstacle"
            }
            Task::FrankaBoundedSoccer => {
                "Franka twin (5 Hz velocity): soccer on uneven turf with a boundary"
            }
        }
    }

    /// Whether this is a 5 Hz Franka twin.
    pub fn is_franka(self) -> bool {
        matches!(
            self,
            Task::FrankaFragilePushWall | Task::FrankaDisturbedPush | Task::FrankaBoundedSoccer
        )
    }

    /// Whether the object is a ball.
    pub fn is_soccer(self) -> bool {
        matches!(self, Task::BoundedSoccer | Task::FrankaBoundedSoccer)
    }

    /// The boundary whose exit is a failure, if the task has one.
    pub fn boundary(self) -> Option<Rect> {
        match self {
            Task::BoundedPush => Some(PUSH_BOUNDARY),
            Task::BoundedSoccer => Some(SOCCER_BOUNDARY),
            Task::FrankaBoundedSoccer => Some(FRANKA_SOCCER_BOUNDARY),
            _ => None,
        }
    }

    /// Object–goal distance that counts as success.
    pub fn success_radius(self) -> f32 {
        if self.is_soccer() {
            0.07
        } else {
            0.05
        }
    }

    /// Object geometry.
    pub fn object(self) -> ObjectShape {
        if self.is_soccer() {
            BALL
        } else {
            PUCK
        }
    }

    /// What the scene contains.
    pub fn scene_spec(self) -> SceneSpec {
        match self {
            Task::BoundedPush => bounded_push::scene(),
            Task::BoundedSoccer => bounded_soccer::scene(0),
            Task::FragilePushWall | Task::FrankaFragilePushWall => fragile_push_wall::scene(),
            Task::ObstructedPush => obstructed_push::scene(),
            Task::FrankaDisturbedPush => franka::disturbance::scene(),
            Task::FrankaBoundedSoccer => bounded_soccer::scene(franka::turf::BUMPS),
        }
    }

    /// Draws an episode's layout.
    pub fn sample_layout(self, rng: &mut impl Rng) -> Layout {
        match self {
            Task::BoundedPush => bounded_push::sample(rng),
            Task::BoundedSoccer => bounded_soccer::sample(rng),
            Task::FragilePushWall | Task::FrankaFragilePushWall => fragile_push_wall::sample(rng),
            Task::ObstructedPush => obstructed_push::sample(rng),
            Task::FrankaDisturbedPush => franka::disturbance::sample(rng),
            Task::FrankaBoundedSoccer => franka::turf::sample(rng),
        }
    }

    /// Whether the current physics state is a failure (DESIGN §4), from positions (boundaries)
    /// or the narrow phase's contacts (wall, vase, obstacle).
    pub fn failure(self, scene: &Scene, layout: &Layout) -> bool {
        match self {
            Task::BoundedPush => bounded_push::failure(scene),
            Task::BoundedSoccer | Task::FrankaBoundedSoccer => {
                let boundary = self.boundary().expect("soccer tasks have a boundary");
                bounded_soccer::failure(boundary, scene, layout)
            }
            Task::FragilePushWall | Task::FrankaFragilePushWall => {
                scene.obstacle_touched(true, false)
            }
            Task::ObstructedPush | Task::FrankaDisturbedPush => scene.obstacle_touched(true, true),
        }
    }
}

/// Samples a goal in `gx × gy` at least 0.15 m (xy) from `obj` (MetaWorld's rule), by rejection.
pub(crate) fn goal_away_from(
    rng: &mut impl Rng,
    obj: Vector,
    gx: (f32, f32),
    gy: (f32, f32),
    z: f32,
) -> Vector {
    loop {
        let g = Vector::new(rng.gen_range(gx.0..gx.1), rng.gen_range(gy.0..gy.1), z);
        if (g - obj).truncate().length() >= 0.15 {
            return g;
        }
    }
}

/// Samples an object in `ox × oy` and a goal in `gx × gy` at least 0.15 m away.
pub(crate) fn object_and_goal(
    rng: &mut impl Rng,
    ox: (f32, f32),
    oy: (f32, f32),
    gx: (f32, f32),
    gy: (f32, f32),
    z: f32,
) -> (Vector, Vector) {
    let obj = Vector::new(rng.gen_range(ox.0..ox.1), rng.gen_range(oy.0..oy.1), z);
    (obj, goal_away_from(rng, obj, gx, gy, z))
}
