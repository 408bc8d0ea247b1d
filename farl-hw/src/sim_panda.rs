//! `sim-panda`: the [`Robot`] trait in-process, no network. A kinematic Panda ([`PandaModel`]:
//! official DH parameters, damped-least-squares IK, joint and Cartesian limits enforced like FCI)
//! driven through the same [`TwistShaper`] as the `franka` adapter. The 1 kHz loop runs inside
//! [`Robot::wait_for`] and [`MotionHandle::join`], on the caller's thread, so runs are
//! deterministic and faster than real time.

use std::sync::{Arc, Mutex, MutexGuard};

use farl_core::{
    ArmMode, ArmState, BuildContext, CartesianVelocityConfig, MotionHandle, Robot, RobotError,
    RobotLimits, Twist,
};
use nalgebra::Vector6;
use serde::Deserialize;

use crate::kinematics::{self, PandaModel, DOF};
use crate::safety::{twist_to_vec, vec_to_twist, ShaperInput, TargetSlot, TwistShaper, DT};

/// Share of the joint velocity limits a target may need (see
/// [`kinematics::joint_velocity_scale`]); the rest is headroom for the rate limiter's overshoot.
pub const JOINT_VELOCITY_FRACTION: f64 = 0.5;

/// Typed config of `sim-panda`.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimPandaConfig {
    /// Starting joints (default: the ready pose).
    pub initial_q: Option<[f64; DOF]>,
}

struct Motion {
    id: u64,
    shaper: TwistShaper,
    target: Arc<TargetSlot>,
    stop: bool,
    seen_seq: u64,
    current: Vector6<f64>,
    target_time: f64,
    finishing: bool,
    result: Option<Result<(), RobotError>>,
}

struct Core {
    model: PandaModel,
    mode: ArmMode,
    errors: Vec<String>,
    tick: u64,
    motion: Option<Motion>,
    next_motion_id: u64,
}

impl Core {
    fn time(&self) -> f64 {
        self.tick as f64 * DT
    }

    /// One 1 kHz cycle.
    fn cycle(&mut self) {
        self.tick += 1;
        let now = self.time();
        let Some(m) = self.motion.as_mut().filter(|m| m.result.is_none()) else {
            return;
        };
        if let Some((tw, seq)) = m.target.try_get() {
            if seq != m.seen_seq {
                m.seen_seq = seq;
                m.target_time = now;
            }
            m.current = twist_to_vec(&tw);
        }
        let pos = self.model.pose().translation.vector;
        let scale = kinematics::joint_velocity_scale(
            &self.model.q,
            &self.model.tool,
            &m.current,
            &kinematics::DQ_MAX,
            JOINT_VELOCITY_FRACTION,
        );
        let shaped = m.shaper.step(&ShaperInput {
            target: m.current * scale,
            target_age: now - m.target_time,
            stopping: m.stop,
            ee_position: pos,
            last_velocity: self.model.deriv.v,
            last_acceleration: self.model.deriv.a,
        });
        let v = match shaped {
            Ok(v) => v,
            Err(e) => {
                m.result = Some(Err(e));
                self.mode = ArmMode::Idle;
                return;
            }
        };
        if m.stop && v.norm() < 1e-5 && self.model.deriv.a.norm() < 1e-2 {
            m.finishing = true;
        }
        match self.model.command(&v).1 {
            Err(violation) => {
                let reason = violation.reason();
                self.errors = vec![reason.clone()];
                self.mode = ArmMode::Reflex;
                m.result = Some(Err(RobotError::Reflex {
                    reasons: vec![reason],
                }));
            }
            Ok(()) if m.finishing => {
                self.model.reset_motion();
                self.mode = ArmMode::Idle;
                m.result = Some(Ok(()));
            }
            Ok(()) => {}
        }
    }

    fn running(&self, id: u64) -> bool {
        self.motion
            .as_ref()
            .is_some_and(|m| m.id == id && m.result.is_none())
    }
}

/// The in-process simulated Panda.
pub struct SimPanda {
    core: Arc<Mutex<Core>>,
    limits: RobotLimits,
}

fn lock(core: &Mutex<Core>) -> MutexGuard<'_, Core> {
    core.lock().unwrap_or_else(|p| p.into_inner())
}

impl SimPanda {
    /// A simulated Panda at rest.
    pub fn new(cfg: &SimPandaConfig) -> Self {
        Self {
            core: Arc::new(Mutex::new(Core {
                model: PandaModel::new(cfg.initial_q.unwrap_or(kinematics::READY_Q)),
                mode: ArmMode::Idle,
                errors: Vec::new(),
                tick: 0,
                motion: None,
                next_motion_id: 1,
            })),
            limits: kinematics::panda_limits(),
        }
    }
}

/// A motion of a [`SimPanda`].
pub struct SimMotion {
    core: Arc<Mutex<Core>>,
    target: Arc<TargetSlot>,
    id: u64,
}

impl MotionHandle for SimMotion {
    fn set_target(&self, twist: Twist) -> Result<(), RobotError> {
        if let Some(e) = self.poll_error() {
            return Err(e);
        }
        self.target.set(twist)
    }
    fn stop(&mut self) -> Result<(), RobotError> {
        if let Some(m) = lock(&self.core).motion.as_mut().filter(|m| m.id == self.id) {
            m.stop = true;
        }
        Ok(())
    }
    fn join(self: Box<Self>) -> Result<(), RobotError> {
        let mut core = lock(&self.core);
        // Bounded: a stopping motion ends within a few hundred cycles; a running one is
        // stepped for at most 60 s of robot time before join gives up.
        for _ in 0..60_000 {
            if !core.running(self.id) {
                break;
            }
            core.cycle();
        }
        match core.motion.as_ref().filter(|m| m.id == self.id) {
            Some(m) => m.result.clone().unwrap_or_else(|| {
                Err(RobotError::InvalidCommand(
                    "join on a motion that was never stopped (stepped 60 s)".into(),
                ))
            }),
            None => Ok(()),
        }
    }
    fn poll_error(&self) -> Option<RobotError> {
        lock(&self.core)
            .motion
            .as_ref()
            .filter(|m| m.id == self.id)
            .and_then(|m| m.result.clone())
            .and_then(|r| r.err())
    }
}

impl Robot for SimPanda {
    fn connect(&mut self) -> Result<(), RobotError> {
        Ok(())
    }

    fn read_state(&mut self) -> Result<ArmState, RobotError> {
        let c = lock(&self.core);
        Ok(ArmState {
            ee_pose: c.model.pose(),
            ee_twist: vec_to_twist(&c.model.deriv.v),
            q: c.model.q.to_vec(),
            dq: kinematics::dls_velocity(
                &kinematics::jacobian(&c.model.q, &c.model.tool),
                &c.model.deriv.v,
                0.02,
            )
            .to_vec(),
            mode: if c.running(c.motion.as_ref().map_or(0, |m| m.id)) {
                ArmMode::Move
            } else {
                c.mode
            },
            errors: c.errors.clone(),
            time: c.time(),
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
        let mut c = lock(&self.core);
        if c.motion.as_ref().is_some_and(|m| m.result.is_none()) {
            return Err(RobotError::InvalidCommand(
                "a motion is already running".into(),
            ));
        }
        if c.mode != ArmMode::Idle {
            return Err(RobotError::Rejected(format!(
                "robot is in mode {:?} (errors: {}); call recover() first",
                c.mode,
                c.errors.join(", ")
            )));
        }
        let id = c.next_motion_id;
        c.next_motion_id += 1;
        let target = Arc::new(TargetSlot::default());
        let now = c.time();
        c.model.reset_motion();
        c.mode = ArmMode::Move;
        c.motion = Some(Motion {
            id,
            shaper,
            target: target.clone(),
            stop: false,
            seen_seq: 0,
            current: Vector6::zeros(),
            target_time: now,
            finishing: false,
            result: None,
        });
        Ok(Box::new(SimMotion {
            core: self.core.clone(),
            target,
            id,
        }))
    }

    fn stop(&mut self) -> Result<(), RobotError> {
        let mut c = lock(&self.core);
        if let Some(m) = c.motion.as_mut() {
            m.stop = true;
        }
        for _ in 0..10_000 {
            if c.motion.as_ref().is_none_or(|m| m.result.is_some()) {
                return Ok(());
            }
            c.cycle();
        }
        Err(RobotError::InvalidCommand(
            "motion did not stop within 10 s".into(),
        ))
    }

    fn recover(&mut self) -> Result<(), RobotError> {
        let mut c = lock(&self.core);
        if c.motion.as_ref().is_some_and(|m| m.result.is_none()) {
            return Err(RobotError::Rejected(
                "cannot recover during a motion".into(),
            ));
        }
        c.mode = ArmMode::Idle;
        c.errors.clear();
        c.model.reset_motion();
        Ok(())
    }

    fn wait_for(&mut self, duration: f64) -> Result<(), RobotError> {
        if !(duration.is_finite() && duration >= 0.0) {
            return Err(RobotError::InvalidCommand(format!("wait_for({duration})")));
        }
        let mut c = lock(&self.core);
        let cycles = (duration / DT).round() as u64;
        for _ in 0..cycles {
            c.cycle();
        }
        Ok(())
    }
}

fn build(cfg: SimPandaConfig, _ctx: &BuildContext) -> farl_core::Result<Box<dyn Robot>> {
    Ok(Box::new(SimPanda::new(&cfg)))
}

farl_core::register_robot!(
    "sim-panda",
    "in-process Panda (DH kinematics, DLS IK, FCI-like limits), same safety chain as franka",
    SimPandaConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moves_deterministically_and_finishes() {
        let run = || {
            let mut r = SimPanda::new(&SimPandaConfig::default());
            let m = r
                .start_cartesian_velocity(&CartesianVelocityConfig::default())
                .unwrap();
            m.set_target(Twist::linear(0.1, 0.0, -0.05)).unwrap();
            r.wait_for(0.5).unwrap();
            let mid = r.read_state().unwrap();
            assert_eq!(mid.mode, ArmMode::Move);
            let mut m = m;
            m.stop().unwrap();
            m.join().unwrap();
            let end = r.read_state().unwrap();
            assert_eq!(end.mode, ArmMode::Idle);
            end.ee_pose.translation.vector
        };
        let a = run();
        assert_eq!(a, run(), "same inputs, same trajectory");
        // ~0.1 m/s for ~0.5 s minus ramps.
        assert!(a.x - 0.307 > 0.035 && a.x - 0.307 < 0.06, "{a}");
        assert!(a.z < 0.487 - 0.015, "{a}");
    }

    #[test]
    fn stale_target_ramps_to_zero_and_box_holds() {
        let mut r = SimPanda::new(&SimPandaConfig::default());
        let cfg = CartesianVelocityConfig::default();
        let m = r.start_cartesian_velocity(&cfg).unwrap();
        m.set_target(Twist::linear(0.0, 0.0, -0.25)).unwrap();
        r.wait_for(0.3).unwrap(); // < 2 policy periods: still moving
        assert!(r.read_state().unwrap().ee_twist.linear.z < -0.2);
        r.wait_for(0.3).unwrap(); // target now 0.6 s old: watchdog
        assert!(r.read_state().unwrap().ee_twist.linear.norm() < 1e-6);
        // Push down into the floor of the box for 3 s, refreshing the target.
        for _ in 0..15 {
            m.set_target(Twist::linear(0.0, 0.0, -0.25)).unwrap();
            r.wait_for(0.2).unwrap();
        }
        let z = r.read_state().unwrap().ee_pose.translation.z;
        assert!(
            z > cfg.workspace_min.z - 0.005 && z < cfg.workspace_min.z + 0.02,
            "{z}"
        );
    }

    #[test]
    fn nan_is_refused_and_recover_clears_a_reflex() {
        // Joint 1 just inside its upper limit; yawing the hand about +z drives it out.
        let mut q = kinematics::READY_Q;
        q[0] = 2.890;
        let mut r = SimPanda::new(&SimPandaConfig { initial_q: Some(q) });
        let cfg = CartesianVelocityConfig {
            workspace_min: nalgebra::Vector3::repeat(-2.0),
            workspace_max: nalgebra::Vector3::repeat(2.0),
            ..CartesianVelocityConfig::default()
        };
        let m = r.start_cartesian_velocity(&cfg).unwrap();
        assert!(matches!(
            m.set_target(Twist::linear(f64::NAN, 0.0, 0.0)),
            Err(RobotError::InvalidCommand(_))
        ));
        m.set_target(Twist {
            linear: nalgebra::Vector3::zeros(),
            angular: nalgebra::Vector3::new(0.0, 0.0, 0.5),
        })
        .unwrap();
        r.wait_for(0.3).unwrap();
        let want = RobotError::Reflex {
            reasons: vec!["joint_position_limits_violation".into()],
        };
        assert_eq!(m.poll_error(), Some(want.clone()));
        assert_eq!(m.join(), Err(want));
        assert_eq!(r.read_state().unwrap().mode, ArmMode::Reflex);
        assert!(matches!(
            r.start_cartesian_velocity(&cfg),
            Err(RobotError::Rejected(_))
        ));
        r.recover().unwrap();
        let m = r.start_cartesian_velocity(&cfg).unwrap();
        r.stop().unwrap();
        m.join().unwrap();
    }
}
