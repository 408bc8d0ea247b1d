//! The end effector: a palm and two fingers on one dynamic body that does not rotate and ignores
//! gravity. Each physics step the env sets its velocity (a stiff velocity controller towards the
//! mocap target); the solver still resolves its contacts, so it cannot squeeze an object into a
//! fixed wall the way an infinitely heavy kinematic body does.

use rapier3d::prelude::*;

/// Half width (x) of the closed finger pair, m: the pushing face is twice this wide.
pub const HAND_HALF_WIDTH: f32 = 0.014;
/// How far the fingertips reach below the hand origin, m.
pub const FINGER_DEPTH: f32 = 0.045;
const FINGER_HALF: [f32; 3] = [0.006, 0.012, 0.025];
const FINGER_Z: f32 = -0.02;
const CLOSED_X: f32 = HAND_HALF_WIDTH - FINGER_HALF[0];
const OPEN_TRAVEL: f32 = 0.03;
const HAND_MASS: f32 = 2.0;
/// Low, so that a hand sliding sideways along a puck steers it by the contact normal instead of
/// dragging it along.
const FINGER_FRICTION: f32 = 0.1;

/// Handles of the hand and its current opening.
#[derive(Clone, Debug)]
pub struct Hand {
    /// The body.
    pub body: RigidBodyHandle,
    palm: ColliderHandle,
    fingers: [ColliderHandle; 2],
    opening: f32,
}

impl Hand {
    pub(crate) fn build(
        bodies: &mut RigidBodySet,
        colliders: &mut ColliderSet,
        groups: InteractionGroups,
    ) -> Self {
        let body = bodies.insert(
            RigidBodyBuilder::dynamic()
                .translation(Vector::new(0.0, 0.6, 0.2))
                .gravity_scale(0.0)
                .lock_rotations()
                .additional_mass(HAND_MASS)
                .can_sleep(false),
        );
        let palm = colliders.insert_with_parent(
            ColliderBuilder::cuboid(0.016, 0.012, 0.01)
                .translation(Vector::new(0.0, 0.0, 0.015))
                .density(0.0)
                .friction(FINGER_FRICTION)
                .friction_combine_rule(CoefficientCombineRule::Min)
                .collision_groups(groups),
            body,
            bodies,
        );
        let finger = |x: f32| {
            ColliderBuilder::cuboid(FINGER_HALF[0], FINGER_HALF[1], FINGER_HALF[2])
                .translation(Vector::new(x, 0.0, FINGER_Z))
                .density(0.0)
                .friction(FINGER_FRICTION)
                .friction_combine_rule(CoefficientCombineRule::Min)
                .collision_groups(groups)
        };
        let left = colliders.insert_with_parent(finger(-CLOSED_X), body, bodies);
        let right = colliders.insert_with_parent(finger(CLOSED_X), body, bodies);
        Self {
            body,
            palm,
            fingers: [left, right],
            opening: 0.0,
        }
    }

    /// Palm and finger colliders.
    pub fn colliders(&self) -> [ColliderHandle; 3] {
        [self.palm, self.fingers[0], self.fingers[1]]
    }

    /// Opening in [0, 1] (0 closed).
    pub fn opening(&self) -> f32 {
        self.opening
    }

    pub(crate) fn set_opening(&mut self, colliders: &mut ColliderSet, opening: f32) {
        let opening = opening.clamp(0.0, 1.0);
        if opening == self.opening {
            return;
        }
        self.opening = opening;
        let x = CLOSED_X + OPEN_TRAVEL * opening;
        for (f, sign) in self.fingers.iter().zip([-1.0, 1.0]) {
            if let Some(c) = colliders.get_mut(*f) {
                c.set_translation_wrt_parent(Vector::new(sign * x, 0.0, FINGER_Z));
            }
        }
    }

    pub(crate) fn restore_opening(&mut self, opening: f32) {
        self.opening = opening;
    }

    pub(crate) fn drive(&self, bodies: &mut RigidBodySet, velocity: Vector) {
        bodies[self.body].set_linvel(velocity, true);
    }

    pub(crate) fn teleport(&self, bodies: &mut RigidBodySet, at: Vector) {
        let b = &mut bodies[self.body];
        b.set_position(Pose::from_translation(at), true);
        b.set_linvel(Vector::ZERO, true);
    }
}
