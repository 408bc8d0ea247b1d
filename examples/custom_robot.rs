//! Another vendor's arm behind farl's `Robot` trait: a simulated UR5e-style 6-DoF arm, registered
//! by name and driven by the very same `RobotEnv` + Franka-twin task + scripted expert as the
//! Panda. Run with `cargo run --release --example custom_robot` (`tests/examples.rs` runs it too).
//!
//! What an implementation provides: kinematics (here standard DH + a numerical Jacobian), a
//! 1 kHz loop that runs every target through farl's `TwistShaper` (low-pass, jerk-limited rate
//! limiting, envelope, workspace box, watchdog) and its own limit checks, and the typed
//! `RobotError`s. Being simulated, it steps itself inside `wait_for`, so runs are deterministic.

use std::sync::{Arc, Mutex};

use farl::core::nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};
use farl::core::registry::{self, BuildContext};
use farl::core::{
    ActMode, ArmMode, ArmState, CartesianVelocityConfig, Env, MotionHandle, Robot, RobotError,
    RobotLimits, Twist,
};
use farl::hw::env::{AutoOperator, RobotEnv, RobotEnvConfig, StateEstimator, TaskFrame, TwinScene};
use farl::hw::safety::{twist_to_vec, vec_to_twist, ShaperInput, TargetSlot, TwistShaper, DT};
use serde::Deserialize;

/// UR5e standard DH rows `(d, a, alpha)`.
const DH: [(f64, f64, f64); 6] = [
    (0.1625, 0.0, std::f64::consts::FRAC_PI_2),
    (0.0, -0.425, 0.0),
    (0.0, -0.3922, 0.0),
    (0.1333, 0.0, std::f64::consts::FRAC_PI_2),
    (0.0997, 0.0, -std::f64::consts::FRAC_PI_2),
    (0.0996, 0.0, 0.0),
];
/// Tool pointing down, in front of the base.
const HOME: [f64; 6] = [
    std::f64::consts::PI,
    -1.9,
    1.9,
    -std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    0.0,
];
const JOINT_SPEED: f64 = std::f64::consts::PI;

fn forward(q: &[f64; 6]) -> Isometry3<f64> {
    let mut t = Isometry3::identity();
    for (i, &(d, a, alpha)) in DH.iter().enumerate() {
        // Standard DH: Rot_z(θ) · Trans_z(d) · Trans_x(a) · Rot_x(α).
        t *= Isometry3::from_parts(
            Translation3::new(0.0, 0.0, d),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), q[i]),
        ) * Isometry3::from_parts(
            Translation3::new(a, 0.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), alpha),
        );
    }
    t
}

/// Joint velocities for a twist: damped least squares on a central-difference Jacobian.
fn joint_velocities(q: &[f64; 6], twist: &Vector6<f64>) -> [f64; 6] {
    let mut j = Matrix6::zeros();
    let h = 1e-6;
    for i in 0..6 {
        let (mut a, mut b) = (*q, *q);
        a[i] -= h;
        b[i] += h;
        let (pa, pb) = (forward(&a), forward(&b));
        let lin = (pb.translation.vector - pa.translation.vector) / (2.0 * h);
        let ang = (pb.rotation * pa.rotation.inverse()).scaled_axis() / (2.0 * h);
        for k in 0..3 {
            j[(k, i)] = lin[k];
            j[(k + 3, i)] = ang[k];
        }
    }
    let jjt = j * j.transpose() + Matrix6::identity() * 1e-4;
    let x = jjt
        .cholesky()
        .map(|c| c.solve(twist))
        .unwrap_or_else(Vector6::zeros);
    let dq = j.transpose() * x;
    [dq[0], dq[1], dq[2], dq[3], dq[4], dq[5]]
}

struct Arm {
    q: [f64; 6],
    v: Vector6<f64>,
    a: Vector6<f64>,
    tick: u64,
    mode: ArmMode,
    errors: Vec<String>,
    motion: Option<Motion>,
}

struct Motion {
    shaper: TwistShaper,
    target: Arc<TargetSlot>,
    seen: u64,
    current: Vector6<f64>,
    since: f64,
    stop: bool,
    result: Option<Result<(), RobotError>>,
}

impl Arm {
    fn cycle(&mut self) {
        self.tick += 1;
        let now = self.tick as f64 * DT;
        let Some(m) = self.motion.as_mut().filter(|m| m.result.is_none()) else {
            return;
        };
        if let Some((tw, seq)) = m.target.try_get() {
            if seq != m.seen {
                (m.seen, m.since) = (seq, now);
            }
            m.current = twist_to_vec(&tw);
        }
        let pose = forward(&self.q);
        let v = match m.shaper.step(&ShaperInput {
            target: m.current,
            target_age: now - m.since,
            stopping: m.stop,
            ee_position: pose.translation.vector,
            last_velocity: self.v,
            last_acceleration: self.a,
        }) {
            Ok(v) => v,
            Err(e) => {
                m.result = Some(Err(e));
                return;
            }
        };
        let dq = joint_velocities(&self.q, &v);
        if dq.iter().any(|x| x.abs() > JOINT_SPEED) {
            // This arm's own protective stop.
            self.mode = ArmMode::Reflex;
            self.errors = vec!["joint_speed_limit".into()];
            m.result = Some(Err(RobotError::Reflex {
                reasons: self.errors.clone(),
            }));
            return;
        }
        for (q, d) in self.q.iter_mut().zip(dq) {
            *q += d * DT;
        }
        self.a = (v - self.v) / DT;
        self.v = v;
        if m.stop && v.norm() < 1e-5 {
            self.mode = ArmMode::Idle;
            m.result = Some(Ok(()));
        }
    }
}

/// The example arm's config: nothing to set but where it starts.
#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
struct SimUrConfig {
    initial_q: Option<[f64; 6]>,
}

struct SimUr {
    arm: Arc<Mutex<Arm>>,
    limits: RobotLimits,
}

struct UrMotion {
    arm: Arc<Mutex<Arm>>,
    target: Arc<TargetSlot>,
}

impl MotionHandle for UrMotion {
    fn set_target(&self, twist: Twist) -> Result<(), RobotError> {
        self.target.set(twist)
    }
    fn stop(&mut self) -> Result<(), RobotError> {
        if let Some(m) = self.arm.lock().unwrap().motion.as_mut() {
            m.stop = true;
        }
        Ok(())
    }
    fn join(self: Box<Self>) -> Result<(), RobotError> {
        let mut arm = self.arm.lock().unwrap();
        for _ in 0..10_000 {
            if let Some(r) = arm.motion.as_ref().and_then(|m| m.result.clone()) {
                return r;
            }
            arm.cycle();
        }
        Err(RobotError::InvalidCommand("join before stop".into()))
    }
    fn poll_error(&self) -> Option<RobotError> {
        let arm = self.arm.lock().unwrap();
        arm.motion
            .as_ref()
            .and_then(|m| m.result.clone())
            .and_then(|r| r.err())
    }
}

impl Robot for SimUr {
    fn connect(&mut self) -> Result<(), RobotError> {
        Ok(())
    }
    fn read_state(&mut self) -> Result<ArmState, RobotError> {
        let a = self.arm.lock().unwrap();
        let running = a.motion.as_ref().is_some_and(|m| m.result.is_none());
        Ok(ArmState {
            ee_pose: forward(&a.q),
            ee_twist: vec_to_twist(&a.v),
            q: a.q.to_vec(),
            dq: joint_velocities(&a.q, &a.v).to_vec(),
            mode: if running { ArmMode::Move } else { a.mode },
            errors: a.errors.clone(),
            time: a.tick as f64 * DT,
        })
    }
    fn limits(&self) -> &RobotLimits {
        &self.limits
    }
    fn start_cartesian_velocity(
        &mut self,
        config: &CartesianVelocityConfig,
    ) -> Result<Box<dyn MotionHandle>, RobotError> {
        let shaper = TwistShaper::new(config, &self.limits)?;
        let mut a = self.arm.lock().unwrap();
        if a.mode == ArmMode::Reflex {
            return Err(RobotError::Rejected(
                "protective stop; call recover()".into(),
            ));
        }
        let target = Arc::new(TargetSlot::default());
        let since = a.tick as f64 * DT;
        (a.v, a.a, a.mode) = (Vector6::zeros(), Vector6::zeros(), ArmMode::Move);
        a.motion = Some(Motion {
            shaper,
            target: target.clone(),
            seen: 0,
            current: Vector6::zeros(),
            since,
            stop: false,
            result: None,
        });
        Ok(Box::new(UrMotion {
            arm: self.arm.clone(),
            target,
        }))
    }
    fn stop(&mut self) -> Result<(), RobotError> {
        let mut a = self.arm.lock().unwrap();
        if let Some(m) = a.motion.as_mut() {
            m.stop = true;
        }
        for _ in 0..10_000 {
            if a.motion.as_ref().is_none_or(|m| m.result.is_some()) {
                break;
            }
            a.cycle();
        }
        Ok(())
    }
    fn recover(&mut self) -> Result<(), RobotError> {
        let mut a = self.arm.lock().unwrap();
        (a.mode, a.v, a.a) = (ArmMode::Idle, Vector6::zeros(), Vector6::zeros());
        a.errors.clear();
        Ok(())
    }
    fn wait_for(&mut self, duration: f64) -> Result<(), RobotError> {
        let mut a = self.arm.lock().unwrap();
        for _ in 0..(duration / DT).round() as u64 {
            a.cycle();
        }
        Ok(())
    }
}

fn build(cfg: SimUrConfig, _ctx: &BuildContext) -> farl::core::Result<Box<dyn Robot>> {
    let limits = RobotLimits {
        q_min: vec![-2.0 * std::f64::consts::PI; 6],
        q_max: vec![2.0 * std::f64::consts::PI; 6],
        dq_max: vec![JOINT_SPEED; 6],
        max_linear_velocity: 1.0,
        max_linear_acceleration: 5.0,
        max_linear_jerk: 2000.0,
        max_angular_velocity: 1.5,
        max_angular_acceleration: 10.0,
        max_angular_jerk: 5000.0,
    };
    Ok(Box::new(SimUr {
        arm: Arc::new(Mutex::new(Arm {
            q: cfg.initial_q.unwrap_or(HOME),
            v: Vector6::zeros(),
            a: Vector6::zeros(),
            tick: 0,
            mode: ArmMode::Idle,
            errors: Vec::new(),
            motion: None,
        })),
        limits,
    }))
}

farl::core::register_robot!(
    "sim-ur5e",
    "example: a simulated UR5e-style arm",
    SimUrConfig,
    build
);

pub fn main() -> anyhow::Result<()> {
    farl::link_all();
    let robot =
        registry::build_robot("sim-ur5e", &Default::default(), &BuildContext::with_seed(0))?;
    let twin = TwinScene::new("franka-fragile-push-wall")?;
    // Calibrate the table to this arm: the task's hand start is where the home pose holds the tool.
    let home = forward(&HOME).translation.vector;
    let table = TaskFrame::failurebench_table();
    let offset = home - table.to_base(&twin.hand_start());
    let frame = TaskFrame {
        base_from_task: Isometry3::from_parts(
            Translation3::from(offset),
            UnitQuaternion::identity(),
        ) * table.base_from_task,
    };
    let cfg = RobotEnvConfig {
        reach: (
            home - Vector3::new(0.45, 0.45, 0.45),
            home + Vector3::new(0.45, 0.45, 0.3),
        ),
        ..RobotEnvConfig::default()
    };
    let mut env = RobotEnv::new(robot, Box::new(twin), Box::new(AutoOperator), frame, cfg)?;
    let task = farl::envs::Task::from_name("franka-fragile-push-wall")?;
    let expert = farl::envs::scripted::expert(task);
    let mut rng = farl::core::rng::rng_from_seed(0);
    let mut obs = vec![0.0; env.spec().obs_dim];
    let mut act = vec![0.0; env.spec().act_dim];
    for ep in 0..3u64 {
        env.reset(ep, &mut obs)?;
        let (mut ret, mut failure) = (0.0, false);
        let success = loop {
            expert.act(&obs, ActMode::Mean, &mut rng, &mut act)?;
            let r = env.step(&act, &mut obs)?;
            ret += r.reward;
            failure |= r.is_failure();
            if r.done() {
                break r.success;
            }
        };
        println!("sim-ur5e episode {ep}: return {ret:.1}, success {success}, failure {failure}");
    }
    env.close()?;
    Ok(())
}
