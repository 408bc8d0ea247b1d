//! Panda kinematics from the official (modified, Craig) DH parameters: forward kinematics, the
//! geometric Jacobian of the end effector and damped-least-squares IK for Cartesian velocities.
//! Used by the mock Franka (to integrate commanded twists) and by `sim-panda`. Fixed-size
//! nalgebra types throughout, so nothing here allocates.

pub mod model;

pub use model::{PandaModel, Violation};

use nalgebra::{Isometry3, Matrix6, SMatrix, Translation3, UnitQuaternion, Vector3, Vector6};

/// Joint count.
pub const DOF: usize = 7;

/// Modified DH rows `(a, d, alpha)` of joints 1..7 (m, m, rad); theta is the joint angle.
pub const PANDA_DH: [(f64, f64, f64); DOF] = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -std::f64::consts::FRAC_PI_2),
    (0.0, 0.316, std::f64::consts::FRAC_PI_2),
    (0.0825, 0.0, std::f64::consts::FRAC_PI_2),
    (-0.0825, 0.384, -std::f64::consts::FRAC_PI_2),
    (0.0, 0.0, std::f64::consts::FRAC_PI_2),
    (0.088, 0.0, std::f64::consts::FRAC_PI_2),
];
/// Joint 7 frame to flange: a pure offset along z.
pub const FLANGE_D: f64 = 0.107;
/// Flange to the Franka Hand's TCP: 0.1034 m along z, rotated −45° about z.
pub const HAND_OFFSET: f64 = 0.1034;

/// The Panda's "ready" configuration (arm above the table, gripper down).
pub const READY_Q: [f64; DOF] = [
    0.0,
    -std::f64::consts::FRAC_PI_4,
    0.0,
    -3.0 * std::f64::consts::FRAC_PI_4,
    0.0,
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_4,
];

/// Joint lower limits, rad (the Panda's datasheet values).
pub const Q_MIN: [f64; DOF] = [
    -2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973,
];
/// Joint upper limits, rad.
pub const Q_MAX: [f64; DOF] = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973];
/// Joint velocity limits, rad/s.
pub const DQ_MAX: [f64; DOF] = [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61];

/// The Panda's limits as a [`farl_core::RobotLimits`].
pub fn panda_limits() -> farl_core::RobotLimits {
    farl_core::RobotLimits {
        q_min: Q_MIN.to_vec(),
        q_max: Q_MAX.to_vec(),
        dq_max: DQ_MAX.to_vec(),
        max_linear_velocity: 1.7,
        max_linear_acceleration: 13.0,
        max_linear_jerk: 6500.0,
        max_angular_velocity: 2.5,
        max_angular_acceleration: 25.0,
        max_angular_jerk: 12500.0,
    }
}

fn dh(a: f64, d: f64, alpha: f64, theta: f64) -> Isometry3<f64> {
    // Modified DH: Rot_x(alpha) · Trans_x(a) · Rot_z(theta) · Trans_z(d).
    let rx = Isometry3::from_parts(
        Translation3::new(a, 0.0, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), alpha),
    );
    let rz = Isometry3::from_parts(
        Translation3::new(0.0, 0.0, d),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta),
    );
    // Rot_x(alpha)·Trans_x(a) == Trans_x(a)·Rot_x(alpha) because the translation is along x.
    rx * rz
}

/// Flange to TCP of the Franka Hand.
pub fn hand_transform() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.0, 0.0, HAND_OFFSET),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -std::f64::consts::FRAC_PI_4),
    )
}

/// Frames of joints 1..7 (each frame's z axis is its joint axis) and of the flange.
pub fn joint_frames(q: &[f64; DOF]) -> ([Isometry3<f64>; DOF], Isometry3<f64>) {
    let mut frames = [Isometry3::identity(); DOF];
    let mut t = Isometry3::identity();
    for (i, &(a, d, alpha)) in PANDA_DH.iter().enumerate() {
        t *= dh(a, d, alpha, q[i]);
        frames[i] = t;
    }
    let flange = t * Isometry3::translation(0.0, 0.0, FLANGE_D);
    (frames, flange)
}

/// Pose of the flange composed with `flange_to_ee`.
pub fn forward(q: &[f64; DOF], flange_to_ee: &Isometry3<f64>) -> Isometry3<f64> {
    joint_frames(q).1 * flange_to_ee
}

/// Geometric Jacobian (rows: linear xyz, angular xyz, base frame) of the point `flange_to_ee`.
pub fn jacobian(q: &[f64; DOF], flange_to_ee: &Isometry3<f64>) -> SMatrix<f64, 6, DOF> {
    let (frames, flange) = joint_frames(q);
    let p_ee = (flange * flange_to_ee).translation.vector;
    let mut j = SMatrix::<f64, 6, DOF>::zeros();
    for (i, f) in frames.iter().enumerate() {
        let z = f.rotation * Vector3::z();
        let lin = z.cross(&(p_ee - f.translation.vector));
        j.fixed_view_mut::<3, 1>(0, i).copy_from(&lin);
        j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
    }
    j
}

/// Joint velocities realising `twist` (linear, angular) by damped least squares,
/// `dq = Jᵀ (J Jᵀ + λ² I)⁻¹ v`; `damping` λ keeps it bounded near singularities.
pub fn dls_velocity(j: &SMatrix<f64, 6, DOF>, twist: &Vector6<f64>, damping: f64) -> [f64; DOF] {
    let jjt: Matrix6<f64> = j * j.transpose() + Matrix6::identity() * (damping * damping);
    let x = jjt
        .cholesky()
        .map(|c| c.solve(twist))
        .unwrap_or_else(Vector6::zeros);
    let dq = j.transpose() * x;
    let mut out = [0.0; DOF];
    out.copy_from_slice(dq.as_slice());
    out
}

/// Factor in (0, 1] by which to scale `twist` so that its joint velocities (by the same DLS the
/// arm uses) stay within `fraction` of `dq_max`. Applied to the *target* before rate limiting,
/// so near singularities the arm slows down smoothly instead of tripping a joint-velocity reflex.
pub fn joint_velocity_scale(
    q: &[f64; DOF],
    flange_to_ee: &Isometry3<f64>,
    twist: &Vector6<f64>,
    dq_max: &[f64],
    fraction: f64,
) -> f64 {
    let dq = dls_velocity(&jacobian(q, flange_to_ee), twist, model::IK_DAMPING);
    dq.iter()
        .zip(dq_max)
        .map(|(v, m)| {
            let allowed = m * fraction;
            if v.abs() > allowed {
                allowed / v.abs()
            } else {
                1.0
            }
        })
        .fold(1.0, f64::min)
}

/// Column-major 4×4 matrix of a pose (the wire format of `O_T_EE`).
pub fn to_column_major(pose: &Isometry3<f64>) -> [f64; 16] {
    let m = pose.to_homogeneous();
    let mut out = [0.0; 16];
    out.copy_from_slice(m.as_slice());
    out
}

/// Pose from a column-major 4×4 matrix (rotation re-orthonormalised).
pub fn from_column_major(m: &[f64; 16]) -> Isometry3<f64> {
    let h = nalgebra::Matrix4::from_column_slice(m);
    let r = nalgebra::Rotation3::from_matrix(&h.fixed_view::<3, 3>(0, 0).into_owned());
    Isometry3::from_parts(
        Translation3::new(h[(0, 3)], h[(1, 3)], h[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_configuration_flange_matches_the_dh_table() {
        // At q = 0 the arm stands straight up: x = a4 + a5 + a7, z = d1 + d3 + d5 - d_flange.
        let p = forward(&[0.0; DOF], &Isometry3::identity())
            .translation
            .vector;
        assert!((p - Vector3::new(0.088, 0.0, 0.926)).norm() < 1e-9, "{p}");
    }

    #[test]
    fn ready_pose_hand_points_down_in_front_of_the_base() {
        let ee = forward(&READY_Q, &hand_transform());
        let p = ee.translation.vector;
        assert!(
            (p.x - 0.307).abs() < 2e-3 && p.y.abs() < 1e-6 && (p.z - 0.487).abs() < 2e-3,
            "{p}"
        );
        let z = ee.rotation * Vector3::z();
        assert!(
            (z - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-6,
            "tool z {z}"
        );
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let q = [0.1, -0.5, 0.2, -2.0, 0.3, 1.7, 0.6];
        let tool = hand_transform();
        let j = jacobian(&q, &tool);
        let h = 1e-6;
        for i in 0..DOF {
            let mut qp = q;
            qp[i] += h;
            let a = forward(&q, &tool);
            let b = forward(&qp, &tool);
            let lin = (b.translation.vector - a.translation.vector) / h;
            let ang = (b.rotation * a.rotation.inverse()).scaled_axis() / h;
            for k in 0..3 {
                assert!((j[(k, i)] - lin[k]).abs() < 1e-4, "lin J[{k},{i}]");
                assert!((j[(k + 3, i)] - ang[k]).abs() < 1e-4, "ang J[{k},{i}]");
            }
        }
    }

    #[test]
    fn dls_tracks_a_twist() {
        let tool = hand_transform();
        let mut q = READY_Q;
        let start = forward(&q, &tool).translation.vector;
        let v = Vector6::new(0.1, -0.05, 0.02, 0.0, 0.0, 0.0);
        for _ in 0..1000 {
            let dq = dls_velocity(&jacobian(&q, &tool), &v, 0.01);
            for i in 0..DOF {
                q[i] += dq[i] * 1e-3;
            }
        }
        let moved = forward(&q, &tool).translation.vector - start;
        assert!(
            (moved - Vector3::new(0.1, -0.05, 0.02)).norm() < 2e-3,
            "{moved}"
        );
    }

    #[test]
    fn column_major_round_trip() {
        let pose = forward(&READY_Q, &hand_transform());
        let back = from_column_major(&to_column_major(&pose));
        assert!((back.translation.vector - pose.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&pose.rotation) < 1e-9);
    }
}
