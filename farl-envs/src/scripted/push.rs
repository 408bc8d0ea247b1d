//! The scripted push controller: reads an observation ([`View`]), chooses where the hand should
//! be next, and emits the action that moves it there. What differs between tasks comes from the
//! task's definition: its waypoints ([`TaskDef::expert_waypoint`]), the obstacle the recovery
//! keeps away from ([`TaskDef::recovery_hazard`]), its boundary, and its [`PushTuning`].

use rapier3d::prelude::{Vec2, Vector};

use crate::control::Control;
use crate::env::SIM_ACTION_SCALE;
use crate::franka;
use crate::scene::{in_net, ObjectShape};
use crate::tasks::{Rect, Task, TaskDef};

/// What the scripted controllers read from an observation.
#[derive(Clone, Copy, Debug)]
pub struct View {
    /// Hand position.
    pub hand: Vector,
    /// Object position.
    pub object: Vector,
    /// Object velocity estimated from the previous step's position.
    pub object_velocity: Vector,
    /// Goal.
    pub goal: Vector,
    /// Vase or block position (None where the observation has none).
    pub obstacle: Option<Vector>,
}

impl View {
    /// Decodes a task's observation.
    ///
    /// # Panics
    /// If `obs` is shorter than the task's observation (the scripted policies check the length
    /// before they decode).
    pub fn decode(task: Task, obs: &[f32]) -> View {
        View::decode_as(task.control(), obstacle_observed(task), obs)
    }

    /// Decodes an observation of control mode `control`, whose obstacle slot is read when
    /// `obstacle` is set.
    fn decode_as(control: Control, obstacle: bool, obs: &[f32]) -> View {
        let v3 = |i: usize| Vector::new(obs[i], obs[i + 1], obs[i + 2]);
        let dt = 1.0 / control.control_hz();
        match control {
            Control::Velocity => View {
                hand: v3(0),
                object: v3(3),
                object_velocity: (v3(3) - v3(6)) / dt,
                goal: v3(9),
                obstacle: obstacle.then(|| v3(12)),
            },
            Control::Mocap => View {
                hand: v3(0),
                object: v3(4),
                object_velocity: (v3(4) - v3(22)) / dt,
                goal: v3(36),
                obstacle: obstacle.then(|| v3(11)),
            },
        }
    }
}

/// Whether the task's observation carries its obstacle for the controller: one placed per
/// episode (vase, block). A fixed wall is known from the task's geometry instead.
fn obstacle_observed(task: Task) -> bool {
    task.scene_spec()
        .obstacle
        .is_some_and(|o| o.is_placed_per_episode())
}

/// How the scripted push controller behaves on a task ([`TaskDef::push_tuning`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PushTuning {
    /// Hand height while moving over things (m); default 0.12, fingertips above a puck and the
    /// Franka block.
    pub transit_z: f32,
    /// Pushing speed as a fraction of the control mode's push step; default 1, and 0.6 for a
    /// ball, which keeps rolling after a touch.
    pub push_speed: f32,
    /// Object–goal distance (xy, m) at which the controller stops pushing and holds the hand
    /// still; default 0.015 for a puck, 0.04 for a ball.
    pub done_radius: f32,
    /// Clearance (m) the hand centre keeps from the centre of an observed obstacle, or None
    /// where the hand may touch it; default None.
    pub hand_clearance: Option<f32>,
    /// The expert first stops an object that is rolling out of the boundary, as the recovery
    /// does, before it pushes again; default false.
    pub intercept_first: bool,
}

impl PushTuning {
    /// The defaults for pushing `object`.
    pub fn for_object(object: ObjectShape) -> Self {
        let ball = matches!(object, ObjectShape::Ball { .. });
        Self {
            transit_z: TRANSIT_Z,
            push_speed: if ball { 0.6 } else { 1.0 },
            done_radius: if ball { 0.04 } else { 0.015 },
            hand_clearance: None,
            intercept_first: false,
        }
    }
}

/// How the scripted *medium* policy falls short of the expert
/// ([`DemoSettings::medium`](crate::demos::DemoSettings::medium)): the same route, driven
/// slower. Both shortfalls are functions of the observation, so a clone of its demos reproduces
/// them (white action noise, by contrast, averages out in a clone and leaves it an expert).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MediumStyle {
    /// Pushing speed as a fraction of the expert's (default 0.25).
    pub push_speed: f32,
    /// Largest action component, as a fraction of the full action (default 0.3): slower
    /// approaches and repositioning.
    pub move_speed: f32,
    /// Gaussian action noise σ of the task demos (default 0.1: a little, so demos cover states
    /// next to the medium policy's route).
    pub noise: f32,
}

impl MediumStyle {
    /// The defaults.
    pub const DEFAULT: Self = Self {
        push_speed: 0.25,
        move_speed: 0.3,
        noise: 0.1,
    };
}

impl Default for MediumStyle {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Controller constants that differ between the 80 Hz mocap tasks and the 5 Hz twins.
#[derive(Clone, Copy, Debug)]
struct Gains {
    /// Largest hand move per control step when repositioning (m).
    max_step: f32,
    /// Hand move per control step while pushing (m).
    push_step: f32,
    /// Action that moves the hand by 1 m in one control step.
    action_per_metre: f32,
    /// How far above pushing height and off the push line the hand may be and still push: the
    /// 5 Hz twins move centimetres per step, so they must tolerate more.
    push_tolerance: (f32, f32),
    /// How close to the approach point behind the object the hand must come before it descends:
    /// under action noise the 5 Hz twins are never within the 80 Hz tasks' 1.2 cm.
    approach_tolerance: f32,
}

impl Gains {
    const fn of(control: Control) -> Gains {
        match control {
            Control::Mocap => Gains {
                max_step: SIM_ACTION_SCALE,
                push_step: 0.003,
                action_per_metre: 1.0 / SIM_ACTION_SCALE,
                push_tolerance: (0.01, 0.012),
                approach_tolerance: 0.012,
            },
            Control::Velocity => Gains {
                max_step: franka::MAX_SPEED / franka::CONTROL_HZ,
                push_step: 0.012,
                action_per_metre: franka::CONTROL_HZ / franka::MAX_SPEED,
                push_tolerance: (0.03, 0.02),
                approach_tolerance: 0.03,
            },
        }
    }
}

/// Hand height while pushing (fingertips 5 mm above the table).
const LOW_Z: f32 = 0.05;
/// Hand height while moving over things (fingertips above a puck and the Franka block).
const TRANSIT_Z: f32 = 0.12;
/// Where the hand waits behind the object before descending (centre distance, m).
const BEHIND: f32 = 0.055;
/// Safety margin to the boundary below which the recovery brings the object back in.
const PULL_BACK_MARGIN: f32 = 0.04;

/// A task's push controller: what it needs of the task, read once from its definition.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Controller {
    task: Task,
    control: Control,
    gains: Gains,
    tuning: PushTuning,
    boundary: Option<Rect>,
    obstacle_observed: bool,
    /// Hand–object centre distance at which the fingers touch the object, plus a margin.
    contact: f32,
    object: ObjectShape,
    /// Object–table friction of the scene (where a sliding puck stops).
    friction: f32,
    /// Linear damping of the object (where a rolling ball stops).
    damping: f32,
    /// Balls rolling into the net are not leaving.
    goal_net: bool,
    /// Largest action component (1 for the expert; [`MediumStyle::move_speed`] for the medium
    /// policy).
    action_limit: f32,
}

impl Controller {
    pub(crate) fn new(task: Task) -> Self {
        let def = task.def();
        let spec = def.scene();
        let control = def.control();
        Self {
            task,
            control,
            gains: Gains::of(control),
            tuning: def.push_tuning(),
            boundary: def.boundary(),
            obstacle_observed: obstacle_observed(task),
            contact: spec.object.radius() + 0.013,
            object: spec.object,
            friction: spec.object_friction,
            damping: spec.object_damping.0,
            goal_net: spec.goal_net,
            action_limit: 1.0,
        }
    }

    /// The expert's controller made sub-optimal by `style`: it pushes at
    /// [`MediumStyle::push_speed`] of the expert's speed and moves the hand at most
    /// [`MediumStyle::move_speed`] of the full action.
    pub(crate) fn medium(task: Task, style: MediumStyle) -> Self {
        let mut c = Self::new(task);
        c.tuning.push_speed *= style.push_speed;
        c.action_limit = style.move_speed;
        c
    }

    fn def(&self) -> &'static dyn TaskDef {
        self.task.def()
    }

    /// Decodes an observation of the task.
    pub(crate) fn view(&self, obs: &[f32]) -> View {
        View::decode_as(self.control, self.obstacle_observed, obs)
    }

    /// Where the expert wants the hand next.
    pub(crate) fn expert_target(&self, v: &View) -> Vector {
        if self.tuning.intercept_first {
            if let Some(t) = self.intercept_leaving_object(v) {
                return t;
            }
        }
        self.push_target(v, self.def().expert_waypoint(v))
    }

    /// Where the careless pusher wants the hand next: the expert's pushing, straight at the goal.
    pub(crate) fn careless_target(&self, v: &View) -> Vector {
        self.push_target(v, v.goal.truncate())
    }

    /// Where the recovery wants the hand next.
    pub(crate) fn recovery_target(&self, v: &View) -> Vector {
        let g = self.gains;
        let obj = v.object.truncate();
        let hand = v.hand.truncate();
        let away_from = |p: Vec2, dist: f32| -> Option<Vector> {
            let d = hand - p;
            (d.length() < dist).then(|| {
                let t = hand + d.normalize_or(Vec2::NEG_Y) * g.max_step;
                Vector::new(t.x, t.y, (v.hand.z + g.max_step).min(TRANSIT_Z))
            })
        };
        // Fragile obstacles first: never stay near them.
        if let Some((p, clear)) = self.def().recovery_hazard(v) {
            if let Some(t) = away_from(p, clear) {
                return t;
            }
        }
        let moving = v.object_velocity.truncate().length() > 0.02;
        if let Some(t) = self.intercept_leaving_object(v) {
            return t;
        }
        let pull_back = self.pull_back_boundary(v);
        // Stop pushing: back away from the object until it is at rest and the hand is clear.
        if let Some(t) = away_from(obj, if moving { 0.09 } else { 0.05 }) {
            if moving || pull_back.is_none() {
                return t;
            }
        }
        if moving {
            return v.hand;
        }
        if let Some(b) = pull_back {
            let (cx, cy) = b.center();
            let inward = (Vec2::new(cx, cy) - obj).normalize_or_zero();
            return self.push_towards(v, obj + inward * 0.06);
        }
        Vector::new(hand.x, hand.y, (v.hand.z + g.max_step).min(TRANSIT_Z))
    }

    /// The action that moves the hand from `hand` to `target` in one control step.
    pub(crate) fn action_towards(&self, hand: Vector, target: Vector, act_out: &mut [f32]) {
        let limit = Vector::splat(self.action_limit);
        let a = ((target - hand) * self.gains.action_per_metre).clamp(-limit, limit);
        act_out[..3].copy_from_slice(&a.to_array());
        if act_out.len() > 3 {
            act_out[3] = 1.0; // gripper closed: the closed fingers are the pusher
        }
    }

    /// The hand target that pushes the object towards `sub` (or holds still at the goal),
    /// keeping the hand itself clear of a fragile obstacle.
    fn push_target(&self, v: &View, sub: Vec2) -> Vector {
        let to_goal = (v.object.truncate() - v.goal.truncate()).length();
        let done = to_goal < self.tuning.done_radius;
        let target = if done {
            v.hand
        } else {
            self.push_towards(v, sub)
        };
        match (self.tuning.hand_clearance, v.obstacle) {
            (Some(clear), Some(o)) => avoid(v.hand, target, o.truncate(), clear),
            _ => target,
        }
    }

    /// Next hand target that pushes the object towards `sub_goal` (stateless).
    fn push_towards(&self, v: &View, sub_goal: Vec2) -> Vector {
        let g = self.gains;
        let obj = v.object.truncate();
        let hand = v.hand.truncate();
        let d = sub_goal - obj;
        let dist = d.length();
        let dir = d.normalize_or(Vec2::Y);
        let perp = dir.perp();
        let rel = hand - obj;
        let along = rel.dot(dir);
        let lat = rel.dot(perp);
        let c = self.contact;
        let (z_tol, lat_tol) = g.push_tolerance;
        let pushing = v.hand.z < LOW_Z + z_tol
            && along < -(c - 0.012)
            && along > -(BEHIND + z_tol)
            && lat.abs() < lat_tol;
        if pushing {
            // Keep the hand on the line behind the object and advance it, slower near the target.
            let push = g.push_step * self.tuning.push_speed;
            let step = push.min(dist * 0.5 + 0.0005);
            let on_line = obj - dir * (c - 0.004) + dir * step;
            let target = hand + (on_line - hand).clamp_length_max(push * 1.5);
            return Vector::new(target.x, target.y, LOW_Z);
        }
        // Knocked off the push line (action noise, a bump) but still low and behind the object:
        // slide back onto the line at pushing height. Lifting and flying round to the approach
        // point would throw away the progress, and under noise the expert would spend its
        // episode re-approaching.
        let knocked_off = dist > 0.05
            && v.hand.z < LOW_Z + 2.0 * z_tol
            && along < -(c - 0.012)
            && along > -(BEHIND + z_tol)
            && lat.abs() < c + lat_tol;
        if knocked_off {
            // Never closer along the line than now: sliding sideways must not push the object.
            let back = obj + dir * along.min(-(c + 0.006));
            let target = hand + (back - hand).clamp_length_max(g.push_step * 1.5);
            return Vector::new(target.x, target.y, LOW_Z);
        }
        self.approach(v, obj - dir * BEHIND)
    }

    /// Next hand target on the way to `pre`, the point behind the object: lift first when low
    /// and near the object, fly over at transit height, descend once there.
    fn approach(&self, v: &View, pre: Vec2) -> Vector {
        let obj = v.object.truncate();
        let hand = v.hand.truncate();
        let off = (hand - pre).length();
        let transit = self.tuning.transit_z;
        let tol = self.gains.approach_tolerance;
        if off > tol {
            if v.hand.z < transit - 0.02 && (hand - obj).length() < BEHIND + 0.03 {
                return Vector::new(hand.x, hand.y, transit);
            }
            let z = if off < 2.5 * tol { v.hand.z } else { transit };
            return Vector::new(pre.x, pre.y, z);
        }
        Vector::new(pre.x, pre.y, LOW_Z)
    }

    /// Where the hand should go to stop an object that is sliding or rolling out of the
    /// boundary: in front of it (over it, if the hand is behind). None when it is at rest, will
    /// stop at least 1 cm inside, or is rolling into the net.
    fn intercept_leaving_object(&self, v: &View) -> Option<Vector> {
        let b = self.boundary?;
        let obj = v.object.truncate();
        let hand = v.hand.truncate();
        let vel = v.object_velocity.truncate();
        if vel.length() <= 0.02 {
            return None;
        }
        let heading = vel.normalize_or_zero();
        let ahead = obj + heading * 0.05;
        let rest = obj + self.rest_offset(vel);
        if b.inset(rest.x, rest.y) >= 0.01 || (self.goal_net && in_net(rest.x, rest.y, v.goal)) {
            return None;
        }
        let in_front =
            (hand - obj).dot(heading) > 0.03 && (hand - obj).dot(heading.perp()).abs() < 0.015;
        if in_front && v.hand.z < LOW_Z + 0.02 {
            // In its way and low: meet it, so it stops against the fingers.
            let meet = obj + heading * (self.contact - 0.004);
            return Some(Vector::new(meet.x, meet.y, LOW_Z));
        }
        let far = (hand - ahead).length() > 0.012;
        let behind = (hand - obj).dot(heading) < 0.03;
        let z = if behind && far { TRANSIT_Z } else { LOW_Z };
        Some(Vector::new(
            ahead.x,
            ahead.y,
            if far {
                z.max(v.hand.z.min(TRANSIT_Z))
            } else {
                LOW_Z
            },
        ))
    }

    /// Where a free object moving at `vel` comes to rest, relative to where it is now: Coulomb
    /// friction for a puck, the damping of a rolling ball.
    fn rest_offset(&self, vel: Vec2) -> Vec2 {
        match self.object {
            ObjectShape::Ball { .. } => vel / self.damping,
            ObjectShape::Puck { .. } => vel * (vel.length() / (2.0 * self.friction * 9.81)),
        }
    }

    /// The boundary the recovery must bring the object back from: the object is within
    /// [`PULL_BACK_MARGIN`] of it (and not in the net).
    fn pull_back_boundary(&self, v: &View) -> Option<Rect> {
        let b = self.boundary?;
        let o = v.object;
        if self.goal_net && in_net(o.x, o.y, v.goal) {
            return None;
        }
        (b.inset(o.x, o.y) < PULL_BACK_MARGIN).then_some(b)
    }
}

/// Pure pursuit around an obstacle at `c`: aim at a point of the circle of radius `radius` a
/// little beyond the tangent from the object at `obj`, going round the shorter way, until the
/// straight line to `goal` passes the obstacle by `line_clearance`. A waypoint for
/// [`TaskDef::expert_waypoint`].
pub fn around(obj: Vec2, goal: Vec2, c: Vec2, radius: f32, line_clearance: f32) -> Vec2 {
    let seg = goal - obj;
    let u = ((c - obj).dot(seg) / seg.length_squared().max(1e-9)).clamp(0.0, 1.0);
    if (obj + seg * u - c).length() >= line_clearance {
        return goal;
    }
    let rel = obj - c;
    let d = rel.length().max(1e-6);
    let theta = rel.y.atan2(rel.x);
    let to_goal = (goal - c).y.atan2((goal - c).x);
    let mut diff = to_goal - theta;
    while diff > std::f32::consts::PI {
        diff -= 2.0 * std::f32::consts::PI;
    }
    while diff < -std::f32::consts::PI {
        diff += 2.0 * std::f32::consts::PI;
    }
    let s = if diff >= 0.0 { 1.0 } else { -1.0 };
    if d > radius + 0.01 {
        let ang = theta + s * ((radius / d).acos() + 0.15);
        return c + Vec2::new(ang.cos(), ang.sin()) * radius;
    }
    // On the circle: push along its tangent, tilted outwards when the object has drifted in (the
    // hand behind it must stay clear of the obstacle).
    let radial = rel / d;
    let dir = (radial.perp() * s + radial * ((radius - d) * 8.0).clamp(-0.6, 0.6)).normalize();
    obj + dir * 0.05
}

/// Bends the hand's path around an obstacle at `c`: straight out when too close, via a point
/// beside it when the straight line to `target` passes within `clear`.
fn avoid(hand: Vector, target: Vector, c: Vec2, clear: f32) -> Vector {
    let h = hand.truncate();
    let t = target.truncate();
    let z = target.z.max(hand.z);
    if (h - c).length() < clear {
        let out = c + (h - c).normalize_or(Vec2::NEG_Y) * (clear + 0.01);
        return Vector::new(out.x, out.y, z);
    }
    let t = if (t - c).length() < clear {
        c + (t - c).normalize_or(Vec2::NEG_Y) * (clear + 0.005)
    } else {
        t
    };
    let target = Vector::new(t.x, t.y, target.z);
    let seg = t - h;
    let u = ((c - h).dot(seg) / seg.length_squared().max(1e-9)).clamp(0.0, 1.0);
    let cp = h + seg * u;
    if u > 0.0 && u < 1.0 && (cp - c).length() < clear {
        let side = (cp - c).normalize_or(seg.perp().normalize_or(Vec2::X));
        let via = c + side * (clear + 0.015);
        return Vector::new(via.x, via.y, z);
    }
    target
}

/// Where the expert of `task` wants the hand next.
pub fn expert_target(task: Task, v: &View) -> Vector {
    Controller::new(task).expert_target(v)
}

/// Where the careless pusher of `task` wants the hand next: the expert's pushing, straight at
/// the goal.
pub fn careless_target(task: Task, v: &View) -> Vector {
    Controller::new(task).careless_target(v)
}

/// Where the recovery of `task` wants the hand next.
pub fn recovery_target(task: Task, v: &View) -> Vector {
    Controller::new(task).recovery_target(v)
}

/// The action of `task` that moves the hand from `hand` to `target` in one control step.
pub fn action_towards(task: Task, hand: Vector, target: Vector, act_out: &mut [f32]) {
    Controller::new(task).action_towards(hand, target, act_out)
}
