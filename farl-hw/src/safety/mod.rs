//! The client-side safety chain every Cartesian-velocity command passes through,
//! once per 1 kHz cycle, before it may reach an arm:
//!
//! target (single slot, written by the slow policy) → watchdog (stale target ⇒ zero) → user
//! envelope → workspace box → low-pass filter → jerk-limited rate limiter → finite check.
//!
//! The filter and the limiter continue from the *robot's* last commanded velocity and
//! acceleration (reported in each state), not from what the client believes it sent, so a lost
//! packet cannot make the next command jump. Shared by the `franka` adapter, `sim-panda` and any
//! other arm (see `examples/custom_robot.rs`). Nothing here allocates.

use std::sync::Mutex;

use farl_core::{CartesianVelocityConfig, RobotError, RobotLimits, Twist};
use nalgebra::{Vector3, Vector6};

/// Control period of the real-time loop, s.
pub const DT: f64 = 1e-3;

/// Fraction of the hard limits the shaper plans with, so rounding and the robot's own finite
/// differences stay below the limits.
const LIMIT_MARGIN: f64 = 0.9;

/// Twist as the wire's `[vx, vy, vz, wx, wy, wz]`.
pub fn twist_to_vec(t: &Twist) -> Vector6<f64> {
    Vector6::new(
        t.linear.x,
        t.linear.y,
        t.linear.z,
        t.angular.x,
        t.angular.y,
        t.angular.z,
    )
}

/// Inverse of [`twist_to_vec`].
pub fn vec_to_twist(v: &Vector6<f64>) -> Twist {
    Twist {
        linear: Vector3::new(v[0], v[1], v[2]),
        angular: Vector3::new(v[3], v[4], v[5]),
    }
}

/// The single-slot target buffer between the slow policy and the 1 kHz loop. The newest target
/// wins; a sequence number lets the loop notice new writes (for the watchdog) without clocks
/// shared between threads.
#[derive(Default)]
pub struct TargetSlot {
    inner: Mutex<(Twist, u64)>,
}

impl TargetSlot {
    /// Writes a new target; non-finite twists are refused here, long before the wire.
    pub fn set(&self, twist: Twist) -> Result<(), RobotError> {
        if !twist.is_finite() {
            return Err(RobotError::InvalidCommand(format!(
                "target twist is not finite: linear {:?}, angular {:?}",
                twist.linear.as_slice(),
                twist.angular.as_slice()
            )));
        }
        let mut g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        g.0 = twist;
        g.1 += 1;
        Ok(())
    }

    /// Non-blocking read for the real-time loop: None when the writer holds the lock right now
    /// (the loop then keeps its previous target for one cycle).
    pub fn try_get(&self) -> Option<(Twist, u64)> {
        self.inner.try_lock().ok().map(|g| *g)
    }
}

/// What the shaper needs from the newest robot state.
#[derive(Clone, Copy, Debug)]
pub struct ShaperInput {
    /// The policy's target.
    pub target: Vector6<f64>,
    /// Robot time since the target was last written, s.
    pub target_age: f64,
    /// Ramp to zero regardless of the target (stop requested).
    pub stopping: bool,
    /// End-effector position in the base frame.
    pub ee_position: Vector3<f64>,
    /// Last commanded twist, as the robot reports it.
    pub last_velocity: Vector6<f64>,
    /// Last commanded acceleration, as the robot reports it.
    pub last_acceleration: Vector6<f64>,
}

/// Per-cycle command shaping for Cartesian-velocity motions.
#[derive(Clone, Debug)]
pub struct TwistShaper {
    cfg: CartesianVelocityConfig,
    // [linear, angular] planned limits (already scaled by the margin).
    v_max: [f64; 2],
    a_max: [f64; 2],
    j_max: [f64; 2],
    gain: f64,
    watchdog: f64,
}

impl TwistShaper {
    /// Builds the chain; refuses envelopes that are non-finite or not positive.
    pub fn new(cfg: &CartesianVelocityConfig, limits: &RobotLimits) -> Result<Self, RobotError> {
        let positive = [
            ("max_linear_speed", cfg.max_linear_speed),
            ("max_angular_speed", cfg.max_angular_speed),
            ("cutoff_hz", cfg.cutoff_hz),
            ("policy_hz", cfg.policy_hz),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(RobotError::InvalidCommand(format!(
                    "CartesianVelocityConfig.{name} must be finite and > 0, got {v}"
                )));
            }
        }
        if (0..3).any(|k| {
            !(cfg.workspace_min[k].is_finite()
                && cfg.workspace_max[k].is_finite()
                && cfg.workspace_min[k] < cfg.workspace_max[k])
        }) {
            return Err(RobotError::InvalidCommand(format!(
                "workspace box min {:?} must be finite and below max {:?}",
                cfg.workspace_min.as_slice(),
                cfg.workspace_max.as_slice()
            )));
        }
        let m = LIMIT_MARGIN;
        Ok(Self {
            cfg: cfg.clone(),
            v_max: [
                (limits.max_linear_velocity * m).min(cfg.max_linear_speed),
                (limits.max_angular_velocity * m).min(cfg.max_angular_speed),
            ],
            a_max: [
                limits.max_linear_acceleration * m,
                limits.max_angular_acceleration * m,
            ],
            j_max: [limits.max_linear_jerk * m, limits.max_angular_jerk * m],
            gain: DT / (DT + 1.0 / (2.0 * std::f64::consts::PI * cfg.cutoff_hz)),
            watchdog: 2.0 / cfg.policy_hz,
        })
    }

    /// The motion's config.
    pub fn config(&self) -> &CartesianVelocityConfig {
        &self.cfg
    }

    /// One cycle: the twist to command now. Errors only when the result is not finite (which
    /// means an input was not), so nothing non-finite is ever sent.
    pub fn step(&self, input: &ShaperInput) -> Result<Vector6<f64>, RobotError> {
        let mut target = input.target;
        if input.stopping || input.target_age > self.watchdog || !all_finite(&target) {
            target = Vector6::zeros();
        }
        for (part, max) in [(0, self.v_max[0]), (3, self.v_max[1])] {
            let mut v = target.fixed_rows_mut::<3>(part);
            let n = v.norm();
            if n > max {
                v *= max / n;
            }
        }
        self.apply_workspace_box(&mut target, input);
        // Low-pass against the robot's last command.
        let filtered = input.last_velocity + (target - input.last_velocity) * self.gain;
        let mut out = Vector6::zeros();
        for (k, part) in [0usize, 3].into_iter().enumerate() {
            let v = rate_limit(
                filtered.fixed_rows::<3>(part).into_owned(),
                input.last_velocity.fixed_rows::<3>(part).into_owned(),
                input.last_acceleration.fixed_rows::<3>(part).into_owned(),
                self.a_max[k],
                self.j_max[k],
            );
            out.fixed_rows_mut::<3>(part).copy_from(&v);
        }
        if !all_finite(&out) {
            return Err(RobotError::InvalidCommand(format!(
                "shaped twist is not finite ({:?}); robot reported velocity {:?}, acceleration {:?}",
                out.as_slice(),
                input.last_velocity.as_slice(),
                input.last_acceleration.as_slice()
            )));
        }
        Ok(out)
    }

    /// Zeroes target axes that would carry the end effector out of the box, looking ahead by
    /// the braking distance so the box holds despite the acceleration limit.
    fn apply_workspace_box(&self, target: &mut Vector6<f64>, input: &ShaperInput) {
        let a = self.a_max[0] * 0.5;
        for k in 0..3 {
            let v = input.last_velocity[k];
            let ahead = input.ee_position[k] + v * v.abs() / (2.0 * a) + v * 0.02;
            let out_high = ahead >= self.cfg.workspace_max[k] && target[k] > 0.0;
            let out_low = ahead <= self.cfg.workspace_min[k] && target[k] < 0.0;
            if out_high || out_low {
                target[k] = 0.0;
            }
        }
    }
}

fn all_finite(v: &Vector6<f64>) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// Moves `v_prev` towards `v_goal` within acceleration `a_max` and jerk `j_max` (norm bounds).
/// The desired acceleration is the largest from which the jerk limit can still bring the
/// acceleration back to zero by the time the velocity error closes (`sqrt(2·j·|e|)`), so a step
/// in the target does not overshoot into oscillation.
fn rate_limit(
    v_goal: Vector3<f64>,
    v_prev: Vector3<f64>,
    a_prev: Vector3<f64>,
    a_max: f64,
    j_max: f64,
) -> Vector3<f64> {
    let e = v_goal - v_prev;
    let dist = e.norm();
    let a_des = if dist > 0.0 {
        let mag = a_max.min((2.0 * j_max * dist).sqrt()).min(dist / DT);
        e * (mag / dist)
    } else {
        Vector3::zeros()
    };
    // a_prev may exceed a_max if the robot reports something odd; clamp it first so the convex
    // step below stays inside the ball.
    let a_prev = clamp_norm(a_prev, a_max);
    let a = a_prev + clamp_norm(a_des - a_prev, j_max * DT);
    v_prev + a * DT
}

fn clamp_norm(v: Vector3<f64>, max: f64) -> Vector3<f64> {
    let n = v.norm();
    if n > max {
        v * (max / n)
    } else {
        v
    }
}

/// Tracks the velocity/acceleration/jerk of a commanded twist sequence by finite differences,
/// as a robot would; used by the mock and by tests to check that commands stay in the limits.
#[derive(Clone, Copy, Debug, Default)]
pub struct MotionDerivatives {
    /// Last velocity.
    pub v: Vector6<f64>,
    /// Last acceleration.
    pub a: Vector6<f64>,
}

/// Peak norms `[linear, angular]` of one step's velocity, acceleration and jerk.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MotionPeaks {
    /// |v| linear, angular.
    pub velocity: [f64; 2],
    /// |a| linear, angular.
    pub acceleration: [f64; 2],
    /// |j| linear, angular.
    pub jerk: [f64; 2],
}

impl MotionPeaks {
    /// Element-wise maximum.
    pub fn max(&mut self, o: &MotionPeaks) {
        for k in 0..2 {
            self.velocity[k] = self.velocity[k].max(o.velocity[k]);
            self.acceleration[k] = self.acceleration[k].max(o.acceleration[k]);
            self.jerk[k] = self.jerk[k].max(o.jerk[k]);
        }
    }
}

impl MotionDerivatives {
    /// Feeds the next commanded twist; returns this step's norms.
    pub fn push(&mut self, v: Vector6<f64>) -> MotionPeaks {
        let a = (v - self.v) / DT;
        let j = (a - self.a) / DT;
        self.v = v;
        self.a = a;
        let n = |x: &Vector6<f64>, p: usize| x.fixed_rows::<3>(p).norm();
        MotionPeaks {
            velocity: [n(&v, 0), n(&v, 3)],
            acceleration: [n(&a, 0), n(&a, 3)],
            jerk: [n(&j, 0), n(&j, 3)],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::panda_limits;

    fn run(
        shaper: &TwistShaper,
        target: Vector6<f64>,
        steps: usize,
        d: &mut MotionDerivatives,
        peaks: &mut MotionPeaks,
        pos: Vector3<f64>,
    ) {
        for _ in 0..steps {
            let v = shaper
                .step(&ShaperInput {
                    target,
                    target_age: 0.0,
                    stopping: false,
                    ee_position: pos,
                    last_velocity: d.v,
                    last_acceleration: d.a,
                })
                .unwrap();
            peaks.max(&d.push(v));
        }
    }

    #[test]
    fn step_changes_stay_within_limits_and_converge() {
        let limits = panda_limits();
        let cfg = CartesianVelocityConfig::default();
        let shaper = TwistShaper::new(&cfg, &limits).unwrap();
        let mut d = MotionDerivatives::default();
        let mut peaks = MotionPeaks::default();
        let pos = Vector3::new(0.5, 0.0, 0.3);
        // 5 Hz steps between extreme targets, including full reversals and rotations.
        let targets = [
            Vector6::new(1.0, 0.0, 0.0, 0.0, 0.0, 2.0),
            Vector6::new(-1.0, 0.5, 0.0, 0.0, 0.0, -2.0),
            Vector6::new(0.0, 0.0, 0.2, 1.0, 0.0, 0.0),
            Vector6::zeros(),
        ];
        for t in targets {
            run(&shaper, t, 200, &mut d, &mut peaks, pos);
            let clipped = {
                let mut c = t;
                for p in [0, 3] {
                    let max = if p == 0 {
                        cfg.max_linear_speed
                    } else {
                        cfg.max_angular_speed
                    };
                    let n = c.fixed_rows::<3>(p).norm();
                    if n > max {
                        c.fixed_rows_mut::<3>(p).scale_mut(max / n);
                    }
                }
                c
            };
            assert!(
                (d.v - clipped).norm() < 1e-6,
                "converged to {:?}, want {:?}",
                d.v,
                clipped
            );
        }
        assert!(
            peaks.velocity[0] <= cfg.max_linear_speed + 1e-9,
            "{peaks:?}"
        );
        assert!(
            peaks.velocity[1] <= cfg.max_angular_speed + 1e-9,
            "{peaks:?}"
        );
        assert!(
            peaks.acceleration[0] <= limits.max_linear_acceleration,
            "{peaks:?}"
        );
        assert!(
            peaks.acceleration[1] <= limits.max_angular_acceleration,
            "{peaks:?}"
        );
        assert!(peaks.jerk[0] <= limits.max_linear_jerk, "{peaks:?}");
        assert!(peaks.jerk[1] <= limits.max_angular_jerk, "{peaks:?}");
        // And the limiter is actually doing work (not trivially slow).
        assert!(
            peaks.acceleration[0] > 0.5 * limits.max_linear_acceleration,
            "{peaks:?}"
        );
    }

    #[test]
    fn watchdog_and_stop_ramp_to_zero() {
        let limits = panda_limits();
        let shaper = TwistShaper::new(&CartesianVelocityConfig::default(), &limits).unwrap();
        let mut d = MotionDerivatives {
            v: Vector6::new(0.2, 0.0, 0.0, 0.0, 0.0, 0.0),
            a: Vector6::zeros(),
        };
        for _ in 0..200 {
            let v = shaper
                .step(&ShaperInput {
                    target: Vector6::new(0.2, 0.0, 0.0, 0.0, 0.0, 0.0),
                    target_age: 0.5, // > 2 policy periods at 5 Hz
                    stopping: false,
                    ee_position: Vector3::new(0.5, 0.0, 0.3),
                    last_velocity: d.v,
                    last_acceleration: d.a,
                })
                .unwrap();
            let p = d.push(v);
            assert!(p.jerk[0] <= limits.max_linear_jerk);
        }
        assert!(d.v.norm() < 1e-6, "{:?}", d.v);
    }

    #[test]
    fn workspace_box_zeroes_the_outward_axis_only() {
        let shaper =
            TwistShaper::new(&CartesianVelocityConfig::default(), &panda_limits()).unwrap();
        let input = ShaperInput {
            target: Vector6::new(0.2, 0.2, 0.0, 0.0, 0.0, 0.0),
            target_age: 0.0,
            stopping: false,
            ee_position: Vector3::new(0.8, 0.0, 0.3), // at the x face of the default box
            last_velocity: Vector6::zeros(),
            last_acceleration: Vector6::zeros(),
        };
        let v = shaper.step(&input).unwrap();
        assert_eq!(v[0], 0.0);
        assert!(v[1] > 0.0);
        // Inward is allowed.
        let v = shaper
            .step(&ShaperInput {
                target: Vector6::new(-0.2, 0.0, 0.0, 0.0, 0.0, 0.0),
                ..input
            })
            .unwrap();
        assert!(v[0] < 0.0);
    }

    #[test]
    fn non_finite_inputs_never_produce_non_finite_output() {
        let shaper =
            TwistShaper::new(&CartesianVelocityConfig::default(), &panda_limits()).unwrap();
        let base = ShaperInput {
            target: Vector6::new(f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0),
            target_age: 0.0,
            stopping: false,
            ee_position: Vector3::new(0.5, 0.0, 0.3),
            last_velocity: Vector6::zeros(),
            last_acceleration: Vector6::zeros(),
        };
        assert!(shaper.step(&base).unwrap().iter().all(|x| x.is_finite()));
        let bad_state = ShaperInput {
            target: Vector6::zeros(),
            last_velocity: Vector6::repeat(f64::INFINITY),
            ..base
        };
        assert!(matches!(
            shaper.step(&bad_state),
            Err(RobotError::InvalidCommand(_))
        ));
        assert!(TargetSlot::default()
            .set(Twist::linear(f64::NAN, 0.0, 0.0))
            .is_err());
        let bad_cfg = CartesianVelocityConfig {
            max_linear_speed: f64::NAN,
            ..Default::default()
        };
        assert!(TwistShaper::new(&bad_cfg, &panda_limits()).is_err());
    }
}
