//! Scripted policies per task (DESIGN §4): MetaWorld-style proportional controllers that read the
//! observation, choose where the hand should be next, and emit the action that moves it there.
//!
//! - **expert**: pushes (or dribbles) the object along task-specific waypoints — around the wall,
//!   past the vase on its far side, straight for the boundary tasks — lifting the hand whenever it
//!   must get behind the object. It is the normalisation reference (return = 100).
//! - **recovery**: from any state, first stops pushing (the hand retreats from the object and from
//!   the wall/vase/block), then, for the boundary tasks, brings an object that is close to the
//!   edge back inwards; it ends with the object at rest in a safe place.
//!
//! Both are stateless functions of the observation, so they can be started from any restored
//! snapshot.

use farl_core::{ActMode, Policy, Result};
use rand::RngCore;
use rapier3d::prelude::{Vec2, Vector};

use crate::env::{SIM_ACTION_SCALE, SIM_ACT_DIM, SIM_OBS_DIM};
use crate::error::EnvError;
use crate::franka;
use crate::tasks::{Rect, Task, VASE_RADIUS, WALL_CENTER, WALL_HALF};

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
    pub fn decode(task: Task, obs: &[f32]) -> View {
        let v3 = |i: usize| Vector::new(obs[i], obs[i + 1], obs[i + 2]);
        if task.is_franka() {
            let dt = 1.0 / franka::CONTROL_HZ;
            let obstacle = (task == Task::FrankaDisturbedPush).then(|| v3(12));
            View {
                hand: v3(0),
                object: v3(3),
                object_velocity: (v3(3) - v3(6)) / dt,
                goal: v3(9),
                obstacle,
            }
        } else {
            let dt = 1.0 / 80.0;
            let obstacle = (task == Task::ObstructedPush).then(|| v3(11));
            View {
                hand: v3(0),
                object: v3(4),
                object_velocity: (v3(4) - v3(22)) / dt,
                goal: v3(36),
                obstacle,
            }
        }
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

const SIM_GAINS: Gains = Gains {
    max_step: SIM_ACTION_SCALE,
    push_step: 0.003,
    action_per_metre: 1.0 / SIM_ACTION_SCALE,
    push_tolerance: (0.01, 0.012),
    approach_tolerance: 0.012,
};
const FRANKA_GAINS: Gains = Gains {
    max_step: franka::MAX_SPEED / franka::CONTROL_HZ,
    push_step: 0.012,
    action_per_metre: franka::CONTROL_HZ / franka::MAX_SPEED,
    push_tolerance: (0.03, 0.02),
    approach_tolerance: 0.03,
};

/// Hand height while pushing (fingertips 5 mm above the table).
const LOW_Z: f32 = 0.05;
/// Hand height while moving over things (fingertips above a puck and the Franka block).
const TRANSIT_Z: f32 = 0.12;
/// Where the hand waits behind the object before descending (centre distance, m).
const BEHIND: f32 = 0.055;

/// Transit height: over the puck, and over the wall where there is one (a hand may touch the
/// wall, but it would block it).
fn transit_z(task: Task) -> f32 {
    match task {
        Task::FragilePushWall | Task::FrankaFragilePushWall => {
            WALL_CENTER[2] + WALL_HALF[2] + crate::scene::FINGER_DEPTH + 0.01
        }
        _ => TRANSIT_Z,
    }
}

fn contact_distance(task: Task) -> f32 {
    task.object().radius() + 0.013
}

/// Next hand target that pushes `object` towards `sub_goal` (stateless).
fn push_towards(task: Task, v: &View, sub_goal: Vec2, g: Gains) -> Vector {
    let obj = v.object.truncate();
    let hand = v.hand.truncate();
    let d = sub_goal - obj;
    let dist = d.length();
    let dir = d.normalize_or(Vec2::Y);
    let perp = dir.perp();
    let rel = hand - obj;
    let along = rel.dot(dir);
    let lat = rel.dot(perp);
    let c = contact_distance(task);
    let (z_tol, lat_tol) = g.push_tolerance;
    let pushing = v.hand.z < LOW_Z + z_tol
        && along < -(c - 0.012)
        && along > -(BEHIND + z_tol)
        && lat.abs() < lat_tol;
    if pushing {
        // Keep the hand on the line behind the object and advance it, slower near the target.
        // A ball is dribbled slower than a puck is pushed: it keeps rolling after a touch.
        let push = if task.is_soccer() {
            g.push_step * 0.6
        } else {
            g.push_step
        };
        let step = push.min(dist * 0.5 + 0.0005);
        let on_line = obj - dir * (c - 0.004) + dir * step;
        let target = hand + (on_line - hand).clamp_length_max(push * 1.5);
        return Vector::new(target.x, target.y, LOW_Z);
    }
    // Knocked off the push line (action noise, a bump) but still low and behind the object: slide
    // back onto the line at pushing height. Lifting and flying round to the approach point would
    // throw away the progress, and under noise the expert would spend its episode re-approaching.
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
    let pre = obj - dir * BEHIND;
    let off = (hand - pre).length();
    let transit = transit_z(task);
    let tol = g.approach_tolerance;
    if off > tol {
        // Lift first when low and near the object, then fly to the point behind it.
        if v.hand.z < transit - 0.02 && (hand - obj).length() < BEHIND + 0.03 {
            return Vector::new(hand.x, hand.y, transit);
        }
        let z = if off < 2.5 * tol { v.hand.z } else { transit };
        return Vector::new(pre.x, pre.y, z);
    }
    Vector::new(pre.x, pre.y, LOW_Z)
}

/// Expert's current waypoint for the object.
fn expert_sub_goal(task: Task, v: &View) -> Vec2 {
    let obj = v.object.truncate();
    let goal = v.goal.truncate();
    match task {
        Task::FragilePushWall | Task::FrankaFragilePushWall => {
            // A short route that keeps WALL_CLEARANCE between puck and wall: diagonally up to the wall's
            // face, the last few centimetres along it, up past its left end, then to the goal.
            let wall_left = WALL_CENTER[0] - WALL_HALF[0];
            let wall_top = WALL_CENTER[1] + WALL_HALF[1];
            let wall_bottom = WALL_CENTER[1] - WALL_HALF[1];
            let r = task.object().radius();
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
        Task::ObstructedPush => {
            let Some(vase) = v.obstacle else { return goal };
            around(
                obj,
                goal,
                vase.truncate(),
                VASE_PATH_RADIUS,
                VASE_LINE_CLEARANCE,
            )
        }
        Task::FrankaDisturbedPush => {
            let Some(block) = v.obstacle else { return goal };
            around(
                obj,
                goal,
                block.truncate(),
                BLOCK_PATH_RADIUS,
                BLOCK_LINE_CLEARANCE,
            )
        }
        Task::BoundedSoccer | Task::FrankaBoundedSoccer => {
            // Line up in front of the mouth, then roll it straight in, so it does not run along
            // the back of the net and out of the success radius.
            if (obj.x - goal.x).abs() > 0.025 && obj.y < goal.y - 0.045 {
                Vec2::new(goal.x, goal.y - 0.06)
            } else {
                goal + Vec2::new(0.0, 0.015)
            }
        }
        _ => goal,
    }
}

/// Clearance the expert keeps between puck and wall (m): tight, as a person pushing a puck past a
/// wall would, so that noisy pushing can touch it (DESIGN §4's failure band; the old 4.5 cm lane
/// gave 0-1% failures at σ = 0.5).
const WALL_CLEARANCE: f32 = 0.02;

/// How far along the wall's face, before its end, the expert's route meets the face (m).
const WALL_FACE_RUN: f32 = 0.05;

/// Radius of the circle around the vase along which the expert steers the puck (m).
const VASE_PATH_RADIUS: f32 = VASE_RADIUS + 0.05;
/// The puck goes straight for the goal once that line passes the vase centre by this much.
const VASE_LINE_CLEARANCE: f32 = VASE_RADIUS + 0.045;

/// Path radius around the Franka block (half diagonal 4.2 cm + puck + margin).
const BLOCK_PATH_RADIUS: f32 = 0.1;
/// Straight-line clearance from the block centre.
const BLOCK_LINE_CLEARANCE: f32 = 0.08;

/// Pure pursuit around an obstacle at `c`: aim at a point of the circle of radius `radius` a
/// little beyond the tangent from the puck, going round the shorter way, until the straight line
/// to the goal passes the obstacle by `line_clearance`.
fn around(obj: Vec2, goal: Vec2, c: Vec2, radius: f32, line_clearance: f32) -> Vec2 {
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
    // On the circle: push along its tangent, tilted outwards when the puck has drifted in (the
    // hand behind it must stay clear of the vase).
    let radial = rel / d;
    let dir = (radial.perp() * s + radial * ((radius - d) * 8.0).clamp(-0.6, 0.6)).normalize();
    obj + dir * 0.05
}

/// Hand-centre clearance the scripted hand keeps from a fragile obstacle's centre (m), or None
/// where the hand may touch it (the wall: only the puck must not).
fn hand_clearance(task: Task) -> Option<f32> {
    match task {
        Task::ObstructedPush => Some(VASE_RADIUS + 0.035),
        Task::FrankaDisturbedPush => Some(0.042 + 0.035),
        _ => None,
    }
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

/// Where the expert wants the hand next.
pub fn expert_target(task: Task, v: &View) -> Vector {
    // The 5 Hz twin's turf bumps launch a dribbled ball sideways; stop it before re-approaching.
    if task == Task::FrankaBoundedSoccer {
        if let Some(t) = intercept_leaving_object(task, v) {
            return t;
        }
    }
    push_target(task, v, expert_sub_goal(task, v))
}

/// Where the careless pusher wants the hand next: the expert's pushing, straight at the goal.
pub fn careless_target(task: Task, v: &View) -> Vector {
    push_target(task, v, v.goal.truncate())
}

/// The hand target that pushes the object towards `sub` (or holds still at the goal), keeping the
/// hand itself clear of a fragile obstacle.
fn push_target(task: Task, v: &View, sub: Vec2) -> Vector {
    let g = gains(task);
    let to_goal = (v.object.truncate() - v.goal.truncate()).length();
    let done = to_goal < if task.is_soccer() { 0.04 } else { 0.015 };
    let target = if done {
        v.hand
    } else {
        push_towards(task, v, sub, g)
    };
    match (hand_clearance(task), v.obstacle) {
        (Some(clear), Some(o)) => avoid(v.hand, target, o.truncate(), clear),
        _ => target,
    }
}

/// Where the recovery wants the hand next.
pub fn recovery_target(task: Task, v: &View) -> Vector {
    let g = gains(task);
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
    match task {
        Task::ObstructedPush | Task::FrankaDisturbedPush => {
            if let Some(o) = v.obstacle {
                let clear = if task == Task::ObstructedPush {
                    0.085
                } else {
                    0.1
                };
                if let Some(t) = away_from(o.truncate(), clear) {
                    return t;
                }
            }
        }
        Task::FragilePushWall | Task::FrankaFragilePushWall => {
            // Closest point of the wall's footprint.
            let c = Vec2::new(WALL_CENTER[0], WALL_CENTER[1]);
            let h = Vec2::new(WALL_HALF[0], WALL_HALF[1]);
            let q = hand.clamp(c - h, c + h);
            if let Some(t) = away_from(q, 0.05) {
                return t;
            }
        }
        _ => {}
    }
    let moving = v.object_velocity.truncate().length() > 0.02;
    if let Some(t) = intercept_leaving_object(task, v) {
        return t;
    }
    // Stop pushing: back away from the object until it is at rest and the hand is clear.
    if let Some(t) = away_from(obj, if moving { 0.09 } else { 0.05 }) {
        if moving || !needs_pull_back(task, v) {
            return t;
        }
    }
    if moving {
        return v.hand;
    }
    if needs_pull_back(task, v) {
        let b = task.boundary().expect("only boundary tasks pull back");
        let (cx, cy) = b.center();
        let inward = (Vec2::new(cx, cy) - obj).normalize_or_zero();
        return push_towards(task, v, obj + inward * 0.06, g);
    }
    Vector::new(hand.x, hand.y, (v.hand.z + g.max_step).min(TRANSIT_Z))
}

/// Where the hand should go to stop an object that is sliding or rolling out of the boundary:
/// in front of it (over it, if the hand is behind). None when it is at rest, will stop at least
/// 1 cm inside, or is rolling into the net.
fn intercept_leaving_object(task: Task, v: &View) -> Option<Vector> {
    let b = task.boundary()?;
    let obj = v.object.truncate();
    let hand = v.hand.truncate();
    let vel = v.object_velocity.truncate();
    if vel.length() <= 0.02 {
        return None;
    }
    let heading = vel.normalize_or_zero();
    let ahead = obj + heading * 0.05;
    let rest = obj + rest_offset(task, vel);
    if b.inset(rest.x, rest.y) >= 0.01
        || (task.is_soccer() && crate::tasks::in_net_point(rest.x, rest.y, v.goal))
    {
        return None;
    }
    let in_front =
        (hand - obj).dot(heading) > 0.03 && (hand - obj).dot(heading.perp()).abs() < 0.015;
    if in_front && v.hand.z < LOW_Z + 0.02 {
        // In its way and low: meet it, so it stops against the fingers.
        let meet = obj + heading * (contact_distance(task) - 0.004);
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
fn rest_offset(task: Task, vel: Vec2) -> Vec2 {
    if task.is_soccer() {
        vel / crate::tasks::BALL_DAMPING.0
    } else {
        vel * (vel.length() / (2.0 * crate::tasks::PUCK_FRICTION * 9.81))
    }
}

/// Safety margin to the boundary below which the recovery brings the object back in.
const PULL_BACK_MARGIN: f32 = 0.04;

fn needs_pull_back(task: Task, v: &View) -> bool {
    let Some(b): Option<Rect> = task.boundary() else {
        return false;
    };
    let o = v.object;
    if task.is_soccer() && crate::tasks::in_net_point(o.x, o.y, v.goal) {
        return false;
    }
    b.inset(o.x, o.y) < PULL_BACK_MARGIN
}

fn gains(task: Task) -> Gains {
    if task.is_franka() {
        FRANKA_GAINS
    } else {
        SIM_GAINS
    }
}

/// The action that moves the hand from `hand` to `target` in one control step.
pub fn action_towards(task: Task, hand: Vector, target: Vector, act_out: &mut [f32]) {
    let g = gains(task);
    let a = ((target - hand) * g.action_per_metre).clamp(Vector::splat(-1.0), Vector::splat(1.0));
    act_out[..3].copy_from_slice(&a.to_array());
    if act_out.len() > 3 {
        act_out[3] = 1.0; // gripper closed: the closed fingers are the pusher
    }
}

/// Which scripted controller.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// Solves the task.
    Expert,
    /// Leads away from failure.
    Recovery,
    /// Pushes the object straight at the goal, ignoring what is in the way (the wall): a careless
    /// policy whose failures give near-failure states where the noisy expert almost never fails.
    Careless,
}

/// A scripted controller as a `farl_core::Policy`.
#[derive(Clone, Debug)]
pub struct Scripted {
    task: Task,
    role: Role,
}

impl Scripted {
    /// The `role` controller of `task`.
    pub fn new(task: Task, role: Role) -> Self {
        Self { task, role }
    }
}

impl Policy for Scripted {
    fn obs_dim(&self) -> usize {
        if self.task.is_franka() {
            franka::OBS_DIM
        } else {
            SIM_OBS_DIM
        }
    }
    fn act_dim(&self) -> usize {
        if self.task.is_franka() {
            franka::ACT_DIM
        } else {
            SIM_ACT_DIM
        }
    }
    fn act(
        &self,
        obs: &[f32],
        _mode: ActMode,
        _rng: &mut dyn RngCore,
        act_out: &mut [f32],
    ) -> Result<()> {
        if obs.len() != self.obs_dim() || act_out.len() != self.act_dim() {
            return Err(farl_core::Error::DimMismatch {
                what: format!(
                    "scripted {:?} policy of {} (obs, action)",
                    self.role,
                    self.task.name()
                ),
                expected: self.obs_dim() * 1000 + self.act_dim(),
                got: obs.len() * 1000 + act_out.len(),
            });
        }
        let v = View::decode(self.task, obs);
        let target = match self.role {
            Role::Expert => expert_target(self.task, &v),
            Role::Recovery => recovery_target(self.task, &v),
            Role::Careless => careless_target(self.task, &v),
        };
        action_towards(self.task, v.hand, target, act_out);
        Ok(())
    }
}

/// The scripted expert of a task.
pub fn expert(task: Task) -> Box<dyn Policy> {
    Box::new(Scripted::new(task, Role::Expert))
}

/// The careless pusher of a task ([`Role::Careless`]).
pub fn careless(task: Task) -> Box<dyn Policy> {
    Box::new(Scripted::new(task, Role::Careless))
}

/// The scripted recovery of a task.
pub fn recovery(task: Task) -> Box<dyn Policy> {
    Box::new(Scripted::new(task, Role::Recovery))
}

/// Uniform random actions in [-1, 1] (a baseline for `farl env rollout --policy random`).
#[derive(Clone, Debug)]
pub struct RandomPolicy {
    obs_dim: usize,
    act_dim: usize,
}

impl RandomPolicy {
    /// For a task's sizes.
    pub fn new(task: Task) -> Self {
        let s = Scripted::new(task, Role::Expert);
        Self {
            obs_dim: s.obs_dim(),
            act_dim: s.act_dim(),
        }
    }
}

impl Policy for RandomPolicy {
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    fn act_dim(&self) -> usize {
        self.act_dim
    }
    fn act(
        &self,
        _obs: &[f32],
        _mode: ActMode,
        rng: &mut dyn RngCore,
        act_out: &mut [f32],
    ) -> Result<()> {
        use rand::Rng;
        for a in act_out.iter_mut() {
            *a = rng.gen_range(-1.0..=1.0);
        }
        Ok(())
    }
}

/// A policy by name: `expert`, `recovery` or `random`.
pub fn by_name(task: Task, name: &str) -> std::result::Result<Box<dyn Policy>, EnvError> {
    match name {
        "expert" => Ok(expert(task)),
        "recovery" => Ok(recovery(task)),
        "careless" => Ok(careless(task)),
        "random" => Ok(Box::new(RandomPolicy::new(task))),
        other => Err(EnvError::UnknownPolicy(other.to_string())),
    }
}

/// Adds Gaussian noise of standard deviation `sigma` to actions, then clips them to [-1, 1]:
/// the "medium expert" of task demos and the exploration of failure demos.
pub fn add_noise(act: &mut [f32], sigma: f32, rng: &mut dyn RngCore) {
    use rand_distr::{Distribution, Normal};
    if sigma > 0.0 {
        let n = Normal::new(0.0f32, sigma).expect("sigma is finite and positive");
        for a in act.iter_mut() {
            *a = (*a + n.sample(rng)).clamp(-1.0, 1.0);
        }
    }
}

/// E[clip(a + N(0, σ²), −1, 1)]: the label a clone of demos noised by [`add_noise`] converges to
/// at a state where the expert acts `a` (clipping pulls it in from ±1). Diagnostics compare clones
/// with it rather than with `a`.
pub fn expected_noisy_action(a: f64, sigma: f64) -> f64 {
    if sigma <= 0.0 {
        return a.clamp(-1.0, 1.0);
    }
    let phi = |x: f64| (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    // Abramowitz–Stegun 7.1.26 erf, good to 1e-7: enough for a diagnostic.
    let cdf = |x: f64| {
        let z = x / std::f64::consts::SQRT_2;
        let t = 1.0 / (1.0 + 0.3275911 * z.abs());
        let y = 1.0
            - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t
                + 0.254829592)
                * t
                * (-z * z).exp();
        0.5 * (1.0 + if z >= 0.0 { y } else { -y })
    };
    let (lo, hi) = ((-1.0 - a) / sigma, (1.0 - a) / sigma);
    -cdf(lo) + (1.0 - cdf(hi)) + a * (cdf(hi) - cdf(lo)) + sigma * (phi(lo) - phi(hi))
}

#[cfg(test)]
mod tests {
    use super::*;
    use farl_core::rng::rng_from_seed;

    #[test]
    fn expected_noisy_action_matches_a_monte_carlo_mean_of_clipped_noise() {
        let mut rng = rng_from_seed(3);
        for &(a, sigma) in &[(0.0, 0.4), (0.3, 0.4), (0.9, 0.4), (1.0, 0.7), (-0.8, 0.9)] {
            let n = 200_000;
            let mut sum = 0.0f64;
            let mut x = [0.0f32];
            for _ in 0..n {
                x[0] = a as f32;
                add_noise(&mut x, sigma as f32, &mut rng);
                sum += x[0] as f64;
            }
            let mc = sum / n as f64;
            let exact = expected_noisy_action(a, sigma);
            assert!(
                (mc - exact).abs() < 0.005,
                "a {a} σ {sigma}: {mc} vs {exact}"
            );
        }
        // Near ±1 clipping pulls the label in; without noise it is the action itself.
        assert!(expected_noisy_action(1.0, 0.4) < 0.9);
        assert_eq!(expected_noisy_action(0.25, 0.0), 0.25);
    }
}
