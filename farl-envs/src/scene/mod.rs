//! The rapier world of one FailureBench episode: table, a dynamic two-finger hand that tracks a
//! commanded velocity (so contacts with walls and vases behave physically), the task
//! object, an optional obstacle and static extras (goal net, turf bumps).
//!
//! Everything that evolves lives in [`PhysicsState`], which is `Clone`: a snapshot is a clone of
//! it (a few µs), and the pipeline (scratch memory only) is never part of it.

mod hand;

pub use hand::{Hand, FINGER_DEPTH, HAND_HALF_WIDTH};

use rapier3d::prelude::*;

/// Physics step: 2.5 ms.
pub const PHYSICS_DT: f32 = 0.0025;
/// Collider group of the table and other ground geometry: the hand never touches it (its z is
/// clamped above the table), so the pair is filtered out instead of simulated.
const GROUP_GROUND: Group = Group::GROUP_1;
const GROUP_HAND: Group = Group::GROUP_2;
const GROUP_OBJECT: Group = Group::GROUP_3;
const GROUP_OBSTACLE: Group = Group::GROUP_4;

/// A contact closer than this (metres) counts as touching. Rapier also reports speculative
/// contacts up to its prediction distance (2 cm); those are not touches.
pub const TOUCH_TOLERANCE: f32 = 1e-3;
/// Relative drift (m) below which rapier may reuse a pair's contacts instead of recomputing them.
pub const CONTACT_RECYCLE_DISTANCE: f32 = 5e-4;

/// The task object.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ObjectShape {
    /// Puck: upright cylinder.
    Puck {
        /// Radius (m).
        radius: f32,
        /// Half of the height (m).
        half_height: f32,
        /// Mass (kg).
        mass: f32,
    },
    /// Ball.
    Ball {
        /// Radius (m).
        radius: f32,
        /// Mass (kg).
        mass: f32,
    },
}

impl ObjectShape {
    /// Height of the object's centre when it rests on the table.
    pub fn rest_height(&self) -> f32 {
        match *self {
            ObjectShape::Puck { half_height, .. } => half_height,
            ObjectShape::Ball { radius, .. } => radius,
        }
    }
    /// Radius in the table plane.
    pub fn radius(&self) -> f32 {
        match *self {
            ObjectShape::Puck { radius, .. } | ObjectShape::Ball { radius, .. } => radius,
        }
    }
}

/// The obstacle whose contacts may be failures.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ObstacleShape {
    /// A fixed box (MetaWorld push-wall's wall) with its centre and half extents.
    Wall {
        /// Centre (m).
        center: [f32; 3],
        /// Half extents (m).
        half: [f32; 3],
    },
    /// An upright cylinder standing on the table, placed per episode.
    Vase {
        /// Radius (m).
        radius: f32,
        /// Full height (m).
        height: f32,
    },
    /// A box a simulated person lifts and puts down elsewhere (kinematic), placed per episode.
    Block {
        /// Half extents (m).
        half: [f32; 3],
    },
}

impl ObstacleShape {
    /// Whether the obstacle is put somewhere new every episode (vase, block), so that a policy
    /// must observe where it is; a wall stands where it was built.
    pub fn is_placed_per_episode(&self) -> bool {
        !matches!(self, ObstacleShape::Wall { .. })
    }
}

/// What to build.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneSpec {
    /// The task object.
    pub object: ObjectShape,
    /// Object–table friction coefficient.
    pub object_friction: f32,
    /// Object linear and angular damping (rolling resistance of a ball on a surface).
    pub object_damping: (f32, f32),
    /// Optional obstacle.
    pub obstacle: Option<ObstacleShape>,
    /// Goal net of a soccer task (three thin walls), placed per episode.
    pub goal_net: bool,
    /// Number of turf bumps (static spheres sunk into the table), placed per episode.
    pub bumps: usize,
}

impl SceneSpec {
    /// `object` on a bare table with object–table friction `friction`: no damping, obstacle,
    /// net or bumps.
    pub const fn new(object: ObjectShape, friction: f32) -> Self {
        Self {
            object,
            object_friction: friction,
            object_damping: (0.0, 0.0),
            obstacle: None,
            goal_net: false,
            bumps: 0,
        }
    }
}

/// Whether (x, y) is inside the net of a goal at `goal` (the mouth counts as part of it).
pub fn in_net(x: f32, y: f32, goal: Vector) -> bool {
    (x - goal.x).abs() <= NET_HALF_WIDTH && y >= goal.y - NET_FRONT && y <= goal.y + NET_BACK
}

/// The three walls of a soccer goal, relative to the goal point (x, y): side walls at
/// x ± `NET_HALF_WIDTH`, back wall at y + `NET_BACK`.
pub const NET_HALF_WIDTH: f32 = 0.1;
/// Distance from the goal point to the inside of the back wall (m).
pub const NET_BACK: f32 = 0.05;
/// How far the side walls reach in front of the goal point (m).
pub const NET_FRONT: f32 = 0.03;
const NET_HEIGHT: f32 = 0.05;
const NET_THICK: f32 = 0.005;

/// Everything that evolves: cloned for snapshots.
#[derive(Clone)]
pub struct PhysicsState {
    bodies: RigidBodySet,
    colliders: ColliderSet,
    islands: IslandManager,
    broad_phase: BroadPhaseBvh,
    narrow_phase: NarrowPhase,
    impulse_joints: ImpulseJointSet,
    multibody_joints: MultibodyJointSet,
    soft_bodies: SoftBodySet,
    ccd: CCDSolver,
}

/// Handles of the scene's parts (valid in every clone of the state they were created in).
#[derive(Clone, Debug)]
pub struct Parts {
    /// The hand body and its colliders.
    pub hand: Hand,
    /// Object body.
    pub object: RigidBodyHandle,
    /// Object collider.
    pub object_collider: ColliderHandle,
    /// Obstacle body and collider, if any.
    pub obstacle: Option<(RigidBodyHandle, ColliderHandle)>,
    /// Net walls (left, right, back).
    pub net: Option<[ColliderHandle; 3]>,
    /// Turf bumps.
    pub bumps: Vec<ColliderHandle>,
    /// Table top.
    pub table: ColliderHandle,
}

/// The rapier world of one env.
pub struct Scene {
    state: PhysicsState,
    initial: PhysicsState,
    pipeline: PhysicsPipeline,
    params: IntegrationParameters,
    parts: Parts,
    spec: SceneSpec,
}

fn groups(member: Group, filter: Group) -> InteractionGroups {
    InteractionGroups::new(member, filter, InteractionTestMode::And)
}

impl Scene {
    /// Builds the scene with the object at the origin; [`Scene::place`] puts things where an
    /// episode wants them.
    pub fn new(spec: SceneSpec) -> Self {
        let mut bodies = RigidBodySet::new();
        let mut colliders = ColliderSet::new();
        // Insertion order fixes the handles and the solver's order: keep it, or episodes change.
        let table = colliders.insert(table());
        let hand = Hand::build(
            &mut bodies,
            &mut colliders,
            groups(GROUP_HAND, GROUP_OBJECT | GROUP_OBSTACLE),
        );
        let (object, object_collider) = insert_object(&spec, &mut bodies, &mut colliders);
        let obstacle = spec
            .obstacle
            .map(|o| insert_obstacle(o, &mut bodies, &mut colliders));
        let net = spec.goal_net.then(|| insert_net(&mut colliders));
        let bumps = (0..spec.bumps).map(|_| colliders.insert(bump())).collect();
        let state = PhysicsState::new(bodies, colliders);
        Self {
            initial: state.clone(),
            state,
            pipeline: PhysicsPipeline::new(),
            params: integration_parameters(),
            parts: Parts {
                hand,
                object,
                object_collider,
                obstacle,
                net,
                bumps,
                table,
            },
            spec,
        }
    }

    /// What the scene was built from.
    pub fn spec(&self) -> &SceneSpec {
        &self.spec
    }

    /// Handles of the parts.
    pub fn parts(&self) -> &Parts {
        &self.parts
    }

    /// Advances the physics by one step of [`PHYSICS_DT`].
    pub fn step(&mut self) {
        let s = &mut self.state;
        self.pipeline.step(
            Vector::new(0.0, 0.0, -9.81),
            &self.params,
            &mut s.islands,
            &mut s.broad_phase,
            &mut s.narrow_phase,
            &mut s.bodies,
            &mut s.colliders,
            &mut s.impulse_joints,
            &mut s.multibody_joints,
            &mut s.soft_bodies,
            &mut s.ccd,
            &(),
            &(),
        );
    }

    /// Teleports the hand, object, obstacle and extras for a new episode, at rest.
    pub fn place(&mut self, placement: &Placement) {
        let s = &mut self.state;
        self.parts.hand.teleport(&mut s.bodies, placement.hand);
        self.parts
            .hand
            .set_opening(&mut s.colliders, placement.grip);
        self.put_object(placement.object);
        let s = &mut self.state;
        if let (Some((b, _)), Some(at)) = (self.parts.obstacle, placement.obstacle) {
            s.bodies[b].set_position(Pose::from_translation(at), true);
            if s.bodies[b].is_kinematic() {
                s.bodies[b].set_next_kinematic_position(Pose::from_translation(at));
            }
        }
        if let Some(net) = self.parts.net {
            let g = placement.goal;
            let side_y = g.y + (NET_BACK - NET_FRONT) / 2.0;
            let z = NET_HEIGHT / 2.0;
            s.colliders[net[0]].set_translation(Vector::new(
                g.x - NET_HALF_WIDTH - NET_THICK,
                side_y,
                z,
            ));
            s.colliders[net[1]].set_translation(Vector::new(
                g.x + NET_HALF_WIDTH + NET_THICK,
                side_y,
                z,
            ));
            s.colliders[net[2]].set_translation(Vector::new(g.x, g.y + NET_BACK + NET_THICK, z));
        }
        for (h, b) in self.parts.bumps.iter().zip(&placement.bumps) {
            // A sphere of radius 0.05 sunk so that `b.w` metres stick out of the table.
            s.colliders[*h].set_translation(Vector::new(b[0], b[1], b[2] - 0.05));
        }
        s.colliders[self.parts.object_collider].set_friction(placement.object_friction);
    }

    /// Starts a new episode: back to the state as built (no contacts, islands or warm-start
    /// impulses of the previous episode, so resets are bitwise deterministic), then `place`.
    pub fn reset(&mut self, placement: &Placement) {
        self.state.clone_from(&self.initial);
        self.pipeline = PhysicsPipeline::new();
        self.parts.hand.restore_opening(0.0);
        self.place(placement);
    }

    /// Sets the hand's velocity for the next physics step (the hand's own controller).
    pub fn drive_hand(&mut self, velocity: Vector) {
        self.parts.hand.drive(&mut self.state.bodies, velocity);
    }

    /// Sets the gripper opening in [0, 1].
    pub fn set_grip(&mut self, opening: f32) {
        self.parts
            .hand
            .set_opening(&mut self.state.colliders, opening);
    }

    /// Current gripper opening.
    pub fn grip(&self) -> f32 {
        self.parts.hand.opening()
    }

    /// Hand position (the body origin, between the finger roots).
    pub fn hand_position(&self) -> Vector {
        self.state.bodies[self.parts.hand.body].translation()
    }

    /// Object position and orientation.
    pub fn object_pose(&self) -> Pose {
        *self.state.bodies[self.parts.object].position()
    }

    /// Object linear velocity.
    pub fn object_velocity(&self) -> Vector {
        self.state.bodies[self.parts.object].linvel()
    }

    /// Whether the object's centre is off the table ([`off_table`]).
    pub fn object_off_table(&self) -> bool {
        off_table(self.object_pose().translation)
    }

    /// Teleports the hand to `at` (at rest), keeping its opening.
    pub fn hand_teleport(&mut self, at: Vector) {
        self.parts.hand.teleport(&mut self.state.bodies, at);
    }

    /// Puts the object at `at`, at rest and upright.
    pub fn put_object(&mut self, at: Vector) {
        let obj = &mut self.state.bodies[self.parts.object];
        obj.set_position(Pose::from_translation(at), true);
        obj.set_linvel(Vector::ZERO, true);
        obj.set_angvel(Vector::ZERO, true);
    }

    /// Sets the object's linear velocity.
    pub fn set_object_velocity(&mut self, v: Vector) {
        self.state.bodies[self.parts.object].set_linvel(v, true);
    }

    /// Obstacle position, if there is an obstacle.
    pub fn obstacle_position(&self) -> Option<Vector> {
        self.parts
            .obstacle
            .map(|(b, _)| self.state.bodies[b].translation())
    }

    /// Moves the kinematic obstacle to `at` (a person putting it down elsewhere).
    pub fn move_obstacle(&mut self, at: Vector) {
        if let Some((b, _)) = self.parts.obstacle {
            // Teleport: a kinematic body would otherwise travel to its stale next position,
            // sweeping through whatever lies between.
            let body = &mut self.state.bodies[b];
            body.set_position(Pose::from_translation(at), true);
            body.set_next_kinematic_position(Pose::from_translation(at));
        }
    }

    /// Whether two colliders touch, from the narrow phase's contact manifolds.
    pub fn touching(&self, a: ColliderHandle, b: ColliderHandle) -> bool {
        self.state
            .narrow_phase
            .contact_pair(a, b)
            .and_then(|p| p.find_deepest_contact())
            .is_some_and(|(_, c)| c.dist <= TOUCH_TOLERANCE)
    }

    /// Whether the obstacle touches the object (`with_object`) or any part of the hand
    /// (`with_hand`).
    pub fn obstacle_touched(&self, with_object: bool, with_hand: bool) -> bool {
        let Some((_, obstacle)) = self.parts.obstacle else {
            return false;
        };
        (with_object && self.touching(obstacle, self.parts.object_collider))
            || (with_hand
                && self
                    .parts
                    .hand
                    .colliders()
                    .iter()
                    .any(|&c| self.touching(obstacle, c)))
    }

    /// The evolving state, for snapshots.
    pub fn state(&self) -> &PhysicsState {
        &self.state
    }

    /// Restores a state captured by [`Scene::state`] of this scene, with the gripper opening
    /// that went with it (the finger colliders are part of the state already).
    pub fn set_state(&mut self, state: &PhysicsState, grip: f32) {
        self.state.clone_from(state);
        self.parts.hand.restore_opening(grip);
    }
}

/// x range of the table top (m).
pub const TABLE_X: (f32, f32) = (-0.7, 0.7);
/// y range of the table top (m).
pub const TABLE_Y: (f32, f32) = (0.2, 1.0);
/// Height of the table's top face (m).
pub const TABLE_TOP_Z: f32 = 0.0;

/// Whether a point is off the table: outside the top's xy rectangle ([`TABLE_X`] × [`TABLE_Y`])
/// or below its top face ([`TABLE_TOP_Z`]). For the object's centre, FailureBench's `off_table`
/// failure.
pub fn off_table(p: Vector) -> bool {
    !(TABLE_X.0..=TABLE_X.1).contains(&p.x)
        || !(TABLE_Y.0..=TABLE_Y.1).contains(&p.y)
        || p.z < TABLE_TOP_Z
}

/// The table top: x∈[−0.7,0.7], y∈[0.2,1.0], its top face at z = 0 ([`TABLE_X`], [`TABLE_Y`],
/// [`TABLE_TOP_Z`]).
fn table() -> ColliderBuilder {
    ColliderBuilder::cuboid(0.7, 0.4, 0.025)
        .translation(Vector::new(0.0, 0.6, -0.025))
        .friction(1.0)
        .collision_groups(groups(GROUP_GROUND, GROUP_OBJECT))
}

/// Inserts the task object, resting on the table at (0, 0.6).
fn insert_object(
    spec: &SceneSpec,
    bodies: &mut RigidBodySet,
    colliders: &mut ColliderSet,
) -> (RigidBodyHandle, ColliderHandle) {
    let (lin, ang) = spec.object_damping;
    let mut body = RigidBodyBuilder::dynamic()
        .translation(Vector::new(0.0, 0.6, spec.object.rest_height()))
        .linear_damping(lin)
        .angular_damping(ang);
    if let ObjectShape::Puck { .. } = spec.object {
        // A puck as tall as it is wide, hit on its top edge, would otherwise fall over and
        // roll away on its side; MetaWorld's puck slides.
        body = body.enabled_rotations(false, false, true);
    }
    let body = bodies.insert(body);
    let shape = match spec.object {
        ObjectShape::Puck {
            radius,
            half_height,
            mass,
        } => upright_cylinder(half_height, radius).mass(mass),
        ObjectShape::Ball { radius, mass } => ColliderBuilder::ball(radius).mass(mass),
    };
    let collider = colliders.insert_with_parent(
        shape
            .friction(spec.object_friction)
            .friction_combine_rule(CoefficientCombineRule::Min)
            .collision_groups(groups(GROUP_OBJECT, Group::ALL)),
        body,
        bodies,
    );
    (body, collider)
}

/// A cylinder standing on its base: rapier cylinders stand along y, so rotated to z.
fn upright_cylinder(half_height: f32, radius: f32) -> ColliderBuilder {
    ColliderBuilder::cylinder(half_height, radius).rotation(Vector::new(
        std::f32::consts::FRAC_PI_2,
        0.0,
        0.0,
    ))
}

/// Inserts the obstacle at its build position (a vase or block is moved per episode).
fn insert_obstacle(
    obstacle: ObstacleShape,
    bodies: &mut RigidBodySet,
    colliders: &mut ColliderSet,
) -> (RigidBodyHandle, ColliderHandle) {
    let (body, shape, at) = match obstacle {
        ObstacleShape::Wall { center, half } => (
            RigidBodyBuilder::fixed(),
            ColliderBuilder::cuboid(half[0], half[1], half[2]),
            Vector::from(center),
        ),
        ObstacleShape::Vase { radius, height } => (
            RigidBodyBuilder::fixed(),
            upright_cylinder(height / 2.0, radius),
            Vector::new(0.0, 0.75, height / 2.0),
        ),
        ObstacleShape::Block { half } => (
            RigidBodyBuilder::kinematic_position_based(),
            ColliderBuilder::cuboid(half[0], half[1], half[2]),
            Vector::new(0.3, 0.75, half[2]),
        ),
    };
    let b = bodies.insert(body.translation(at));
    let c = colliders.insert_with_parent(
        shape
            .friction(0.5)
            .collision_groups(groups(GROUP_OBSTACLE, GROUP_OBJECT | GROUP_HAND)),
        b,
        bodies,
    );
    (b, c)
}

/// Inserts the three walls of a goal net (left, right, back); [`Scene::place`] moves them to the
/// episode's goal.
fn insert_net(colliders: &mut ColliderSet) -> [ColliderHandle; 3] {
    let wall = |hx: f32, hy: f32| {
        ColliderBuilder::cuboid(hx, hy, NET_HEIGHT / 2.0)
            .friction(0.3)
            .collision_groups(groups(GROUP_GROUND, GROUP_OBJECT))
    };
    let side = (NET_FRONT + NET_BACK) / 2.0;
    [
        colliders.insert(wall(NET_THICK, side)),
        colliders.insert(wall(NET_THICK, side)),
        colliders.insert(wall(NET_HALF_WIDTH + NET_THICK, NET_THICK)),
    ]
}

/// A turf bump, parked under the table until [`Scene::place`] positions it.
fn bump() -> ColliderBuilder {
    ColliderBuilder::ball(0.05)
        .translation(Vector::new(0.0, 0.0, -1.0))
        .collision_groups(groups(GROUP_GROUND, GROUP_OBJECT))
}

fn integration_parameters() -> IntegrationParameters {
    IntegrationParameters {
        dt: PHYSICS_DT,
        // Five 2.5 ms steps per control step already resolve contacts finely; one solver
        // iteration per step keeps the puck scene above 27k control steps/s (`farl env bench`).
        num_solver_iterations: 1,
        normalized_prediction_distance: 0.002,
        // rapier 0.36 "recycles" a touching pair's contacts (frozen points and normal) until
        // the relative pose drifts by 0.05 length units: 5 cm here, more than the puck's
        // radius. A finger sliding off the puck kept pushing it from 1-2 cm away (the solver
        // acts on the frozen contact) and wall/vase contacts went stale. 0.5 mm keeps the
        // speed-up for what rests (object on the table) without gluing what slides.
        normalized_contact_recycle_distance: CONTACT_RECYCLE_DISTANCE,
        ..IntegrationParameters::default()
    }
}

impl PhysicsState {
    /// A fresh world holding `bodies` and `colliders`: no contacts, islands or impulses yet.
    fn new(bodies: RigidBodySet, colliders: ColliderSet) -> Self {
        Self {
            bodies,
            colliders,
            islands: IslandManager::new(),
            broad_phase: BroadPhaseBvh::new(),
            narrow_phase: NarrowPhase::new(),
            impulse_joints: ImpulseJointSet::new(),
            multibody_joints: MultibodyJointSet::new(),
            soft_bodies: SoftBodySet::new(),
            ccd: CCDSolver::new(),
        }
    }
}

/// Where an episode puts things.
#[derive(Clone, Debug, PartialEq)]
pub struct Placement {
    /// Hand position.
    pub hand: Vector,
    /// Gripper opening in [0, 1].
    pub grip: f32,
    /// Object position.
    pub object: Vector,
    /// Goal point (positions the net).
    pub goal: Vector,
    /// Obstacle position (vase, block); ignored for a fixed wall.
    pub obstacle: Option<Vector>,
    /// Turf bumps: (x, y, protrusion).
    pub bumps: Vec<[f32; 3]>,
    /// Object–table friction this episode.
    pub object_friction: f32,
}
