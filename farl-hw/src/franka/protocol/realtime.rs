//! The 1 kHz UDP channel: [`RobotState`] (robot → client, 2373 bytes) and [`RobotCommand`]
//! (client → robot, 370 bytes), packed little-endian structs. Both are plain fixed-size data, so
//! encoding and decoding never allocate (the real-time loop calls them every millisecond).

use super::wire::*;
use super::{wire_enum, CodecError};

/// Length of a `RobotState` datagram.
pub const ROBOT_STATE_SIZE: usize = 2373;
/// Length of a `RobotCommand` datagram.
pub const ROBOT_COMMAND_SIZE: usize = 370;
/// Number of error / reflex-reason flags in a state.
pub const NUM_ERRORS: usize = 41;

/// Names of the error flags by bit index. Indices 4, 6, 7 and 25 are the protocol's; the other
/// names are this implementation's, and bits without a name here print as `error_bit_N`.
pub const ERROR_NAMES: [&str; NUM_ERRORS] = {
    let mut n = [""; NUM_ERRORS];
    n[0] = "joint_position_limits_violation";
    n[1] = "cartesian_position_limits_violation";
    n[2] = "self_collision_avoidance_violation";
    n[3] = "joint_velocity_violation";
    n[4] = "cartesian_velocity_violation";
    n[5] = "force_control_safety_violation";
    n[6] = "joint_reflex";
    n[7] = "cartesian_reflex";
    n[18] = "cartesian_motion_generator_velocity_limits_violation";
    n[19] = "cartesian_motion_generator_velocity_discontinuity";
    n[20] = "cartesian_motion_generator_acceleration_discontinuity";
    n[25] = "communication_constraints_violation";
    n
};

/// Error bit: Cartesian velocity over the limit.
pub const ERR_CARTESIAN_VELOCITY: usize = 4;
/// Error bit: joint velocity over the limit.
pub const ERR_JOINT_VELOCITY: usize = 3;
/// Error bit: joint collision reflex.
pub const ERR_JOINT_REFLEX: usize = 6;
/// Error bit: Cartesian collision reflex.
pub const ERR_CARTESIAN_REFLEX: usize = 7;
/// Error bit: commanded Cartesian velocity over the motion-generator limit.
pub const ERR_CARTESIAN_MG_VELOCITY: usize = 18;
/// Error bit: commanded Cartesian acceleration over the limit.
pub const ERR_CARTESIAN_MG_ACCELERATION: usize = 19;
/// Error bit: commanded Cartesian jerk over the limit.
pub const ERR_CARTESIAN_MG_JERK: usize = 20;
/// Error bit: too many lost or late commands.
pub const ERR_COMMUNICATION: usize = 25;

/// Name of error bit `i` (see [`ERROR_NAMES`]).
pub fn error_name(i: usize) -> String {
    match ERROR_NAMES.get(i) {
        Some(n) if !n.is_empty() => (*n).to_string(),
        _ => format!("error_bit_{i}"),
    }
}

wire_enum!(
    /// Motion generator as the state reports it (numbered differently from Move's).
    MotionGeneratorModeState: u8 {
        /// No motion.
        Idle = 0,
        /// Joint positions.
        JointPosition = 1,
        /// Joint velocities.
        JointVelocity = 2,
        /// Cartesian pose.
        CartesianPosition = 3,
        /// Cartesian twist.
        CartesianVelocity = 4,
    }
);

wire_enum!(
    /// Controller as the state reports it.
    ControllerModeState: u8 {
        /// Joint impedance.
        JointImpedance = 0,
        /// Cartesian impedance.
        CartesianImpedance = 1,
        /// Torques from the client.
        ExternalController = 2,
        /// Something else.
        Other = 3,
    }
);

wire_enum!(
    /// What the robot is doing.
    RobotMode: u8 {
        /// Not one of the others.
        Other = 0,
        /// Ready, no motion.
        Idle = 1,
        /// Executing a Move.
        Move = 2,
        /// Hand guiding.
        Guiding = 3,
        /// A reflex stopped the robot.
        Reflex = 4,
        /// The user stop is pressed.
        UserStopped = 5,
        /// Recovering from an error.
        AutomaticErrorRecovery = 6,
    }
);

impl From<RobotMode> for farl_core::ArmMode {
    fn from(m: RobotMode) -> Self {
        use farl_core::ArmMode as A;
        match m {
            RobotMode::Other => A::Other,
            RobotMode::Idle => A::Idle,
            RobotMode::Move => A::Move,
            RobotMode::Guiding => A::Guiding,
            RobotMode::Reflex => A::Reflex,
            RobotMode::UserStopped => A::UserStopped,
            RobotMode::AutomaticErrorRecovery => A::AutomaticErrorRecovery,
        }
    }
}

/// Declares the `f64`-array fields of `RobotState` once, with their byte offsets; the struct,
/// the codec and the offset table used by the golden tests all come from this list.
macro_rules! state_f64_fields {
    ($($(#[$doc:meta])* $field:ident : $n:literal @ $off:literal),+ $(,)?) => {
        /// One robot state, as sent every millisecond. Matrices are column-major `[f64; 16]`.
        #[derive(Clone, Copy, Debug, PartialEq)]
        pub struct RobotState {
            /// Robot clock in milliseconds; also the id a command must echo.
            pub message_id: u64,
            $($(#[$doc])* pub $field: [f64; $n],)+
            /// End-effector mass, kg.
            pub m_ee: f64,
            /// Payload mass, kg.
            pub m_load: f64,
            /// Motion generator running.
            pub motion_generator_mode: MotionGeneratorModeState,
            /// Controller running.
            pub controller_mode: ControllerModeState,
            /// Active error flags (see [`ERROR_NAMES`]).
            pub errors: [bool; NUM_ERRORS],
            /// Flags that caused the last reflex.
            pub reflex_reason: [bool; NUM_ERRORS],
            /// Robot mode.
            pub robot_mode: RobotMode,
            /// Share of commands received in time over the last 100 cycles, 0..=1.
            pub control_command_success_rate: f64,
        }

        /// (name, length, byte offset) of every `f64`-array field of [`RobotState`].
        pub const STATE_F64_FIELDS: &[(&str, usize, usize)] = &[$((stringify!($field), $n, $off)),+];

        impl RobotState {
            /// Encodes into a datagram buffer.
            pub fn encode(&self, buf: &mut [u8; ROBOT_STATE_SIZE]) {
                put_u64(buf, 0, self.message_id);
                $(put_f64s(buf, $off, &self.$field);)+
                put_f64(buf, 776, self.m_ee);
                put_f64(buf, 880, self.m_load);
                put_u8(buf, 2280, self.motion_generator_mode.to_wire());
                put_u8(buf, 2281, self.controller_mode.to_wire());
                put_bools(buf, 2282, &self.errors);
                put_bools(buf, 2323, &self.reflex_reason);
                put_u8(buf, 2364, self.robot_mode.to_wire());
                put_f64(buf, 2365, self.control_command_success_rate);
            }

            /// Decodes a datagram, checking its length, enums and bools.
            pub fn decode(buf: &[u8]) -> Result<RobotState, CodecError> {
                if buf.len() != ROBOT_STATE_SIZE {
                    return Err(CodecError::WrongSize {
                        what: "RobotState",
                        expected: ROBOT_STATE_SIZE,
                        got: buf.len(),
                    });
                }
                Ok(RobotState {
                    message_id: get_u64(buf, 0),
                    $($field: get_f64s(buf, $off),)+
                    m_ee: get_f64(buf, 776),
                    m_load: get_f64(buf, 880),
                    motion_generator_mode: MotionGeneratorModeState::from_wire(get_u8(buf, 2280))?,
                    controller_mode: ControllerModeState::from_wire(get_u8(buf, 2281))?,
                    errors: get_bools(buf, 2282, "RobotState.errors")?,
                    reflex_reason: get_bools(buf, 2323, "RobotState.reflex_reason")?,
                    robot_mode: RobotMode::from_wire(get_u8(buf, 2364))?,
                    control_command_success_rate: get_f64(buf, 2365),
                })
            }
        }
    };
}

state_f64_fields! {
    /// Measured end-effector pose in the base frame.
    o_t_ee: 16 @ 8,
    /// Desired end-effector pose.
    o_t_ee_d: 16 @ 136,
    /// Flange to end effector.
    f_t_ee: 16 @ 264,
    /// End effector to stiffness frame.
    ee_t_k: 16 @ 392,
    /// Flange to nominal end effector.
    f_t_ne: 16 @ 520,
    /// Nominal end effector to end effector.
    ne_t_ee: 16 @ 648,
    /// End-effector inertia.
    i_ee: 9 @ 784,
    /// End-effector centre of mass in the flange frame.
    f_x_cee: 3 @ 856,
    /// Payload inertia.
    i_load: 9 @ 888,
    /// Payload centre of mass.
    f_x_cload: 3 @ 960,
    /// Measured elbow.
    elbow: 2 @ 984,
    /// Desired elbow.
    elbow_d: 2 @ 1000,
    /// Measured joint torques.
    tau_j: 7 @ 1016,
    /// Desired joint torques.
    tau_j_d: 7 @ 1072,
    /// Torque derivatives.
    dtau_j: 7 @ 1128,
    /// Measured joint positions.
    q: 7 @ 1184,
    /// Desired joint positions.
    q_d: 7 @ 1240,
    /// Measured joint velocities.
    dq: 7 @ 1296,
    /// Desired joint velocities.
    dq_d: 7 @ 1352,
    /// Desired joint accelerations.
    ddq_d: 7 @ 1408,
    /// Joint contact levels.
    joint_contact: 7 @ 1464,
    /// Cartesian contact levels.
    cartesian_contact: 6 @ 1520,
    /// Joint collision levels.
    joint_collision: 7 @ 1568,
    /// Cartesian collision levels.
    cartesian_collision: 6 @ 1624,
    /// Filtered external torque estimate.
    tau_ext_hat_filtered: 7 @ 1672,
    /// External wrench in the base frame.
    o_f_ext_hat_k: 6 @ 1728,
    /// External wrench in the stiffness frame.
    k_f_ext_hat_k: 6 @ 1776,
    /// Desired end-effector twist.
    o_dp_ee_d: 6 @ 1824,
    /// Gravity direction/acceleration in the base frame.
    o_ddp_o: 3 @ 1872,
    /// Last commanded elbow.
    elbow_c: 2 @ 1896,
    /// Last commanded elbow velocity.
    delbow_c: 2 @ 1912,
    /// Last commanded elbow acceleration.
    ddelbow_c: 2 @ 1928,
    /// Last commanded end-effector pose.
    o_t_ee_c: 16 @ 1944,
    /// Last commanded end-effector twist (what the client's rate limiter continues from).
    o_dp_ee_c: 6 @ 2072,
    /// Last commanded end-effector acceleration.
    o_ddp_ee_c: 6 @ 2120,
    /// Motor positions.
    theta: 7 @ 2168,
    /// Motor velocities.
    dtheta: 7 @ 2224,
}

impl Default for RobotState {
    fn default() -> Self {
        let mut identity = [0.0; 16];
        for i in 0..4 {
            identity[i * 5] = 1.0;
        }
        let mut s = RobotState::decode(&[0u8; ROBOT_STATE_SIZE]).expect("all-zero state is valid");
        s.o_t_ee = identity;
        s.o_t_ee_d = identity;
        s.f_t_ee = identity;
        s.ee_t_k = identity;
        s.f_t_ne = identity;
        s.ne_t_ee = identity;
        s.o_t_ee_c = identity;
        s.control_command_success_rate = 1.0;
        s
    }
}

impl RobotState {
    /// Names of the set error flags.
    pub fn error_names(&self) -> Vec<String> {
        flag_names(&self.errors)
    }
    /// Names of the set reflex-reason flags.
    pub fn reflex_names(&self) -> Vec<String> {
        flag_names(&self.reflex_reason)
    }
}

fn flag_names(flags: &[bool; NUM_ERRORS]) -> Vec<String> {
    flags
        .iter()
        .enumerate()
        .filter(|(_, &b)| b)
        .map(|(i, _)| error_name(i))
        .collect()
}

/// One command, sent once per received state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobotCommand {
    /// Must equal the `message_id` of the newest received state.
    pub message_id: u64,
    /// Commanded joint positions (joint-position mode).
    pub q_c: [f64; 7],
    /// Commanded joint velocities (joint-velocity mode).
    pub dq_c: [f64; 7],
    /// Commanded pose, column-major (Cartesian-position mode).
    pub o_t_ee_c: [f64; 16],
    /// Commanded twist `[vx, vy, vz, wx, wy, wz]` (Cartesian-velocity mode).
    pub o_dp_ee_c: [f64; 6],
    /// Commanded elbow.
    pub elbow_c: [f64; 2],
    /// Whether `elbow_c` is used.
    pub valid_elbow: bool,
    /// The last command of a motion: the robot finishes it and returns to Idle.
    pub motion_generation_finished: bool,
    /// Commanded torques (external controller).
    pub tau_j_d: [f64; 7],
}

impl Default for RobotCommand {
    fn default() -> Self {
        Self {
            message_id: 0,
            q_c: [0.0; 7],
            dq_c: [0.0; 7],
            o_t_ee_c: [0.0; 16],
            o_dp_ee_c: [0.0; 6],
            elbow_c: [0.0; 2],
            valid_elbow: false,
            motion_generation_finished: false,
            tau_j_d: [0.0; 7],
        }
    }
}

/// Byte offset of the motion block in a command.
const MOTION: usize = 8;
/// Byte offset of the control block in a command.
const CONTROL: usize = 314;

impl RobotCommand {
    /// Encodes into a datagram buffer.
    pub fn encode(&self, buf: &mut [u8; ROBOT_COMMAND_SIZE]) {
        put_u64(buf, 0, self.message_id);
        put_f64s(buf, MOTION, &self.q_c);
        put_f64s(buf, MOTION + 56, &self.dq_c);
        put_f64s(buf, MOTION + 112, &self.o_t_ee_c);
        put_f64s(buf, MOTION + 240, &self.o_dp_ee_c);
        put_f64s(buf, MOTION + 288, &self.elbow_c);
        put_u8(buf, MOTION + 304, u8::from(self.valid_elbow));
        put_u8(buf, MOTION + 305, u8::from(self.motion_generation_finished));
        put_f64s(buf, CONTROL, &self.tau_j_d);
    }

    /// Decodes a datagram, checking its length and bools.
    pub fn decode(buf: &[u8]) -> Result<RobotCommand, CodecError> {
        if buf.len() != ROBOT_COMMAND_SIZE {
            return Err(CodecError::WrongSize {
                what: "RobotCommand",
                expected: ROBOT_COMMAND_SIZE,
                got: buf.len(),
            });
        }
        Ok(RobotCommand {
            message_id: get_u64(buf, 0),
            q_c: get_f64s(buf, MOTION),
            dq_c: get_f64s(buf, MOTION + 56),
            o_t_ee_c: get_f64s(buf, MOTION + 112),
            o_dp_ee_c: get_f64s(buf, MOTION + 240),
            elbow_c: get_f64s(buf, MOTION + 288),
            valid_elbow: get_bool(buf, MOTION + 304, "RobotCommand.valid_elbow")?,
            motion_generation_finished: get_bool(
                buf,
                MOTION + 305,
                "RobotCommand.motion_generation_finished",
            )?,
            tau_j_d: get_f64s(buf, CONTROL),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f64_at(b: &[u8], o: usize) -> f64 {
        f64::from_le_bytes(b[o..o + 8].try_into().unwrap())
    }

    /// Every offset of the protocol's layout, typed in again here (not derived from the codec's table).
    const SPEC_OFFSETS: &[(&str, usize, usize)] = &[
        ("o_t_ee", 16, 8),
        ("o_t_ee_d", 16, 136),
        ("f_t_ee", 16, 264),
        ("ee_t_k", 16, 392),
        ("f_t_ne", 16, 520),
        ("ne_t_ee", 16, 648),
        ("i_ee", 9, 784),
        ("f_x_cee", 3, 856),
        ("i_load", 9, 888),
        ("f_x_cload", 3, 960),
        ("elbow", 2, 984),
        ("elbow_d", 2, 1000),
        ("tau_j", 7, 1016),
        ("tau_j_d", 7, 1072),
        ("dtau_j", 7, 1128),
        ("q", 7, 1184),
        ("q_d", 7, 1240),
        ("dq", 7, 1296),
        ("dq_d", 7, 1352),
        ("ddq_d", 7, 1408),
        ("joint_contact", 7, 1464),
        ("cartesian_contact", 6, 1520),
        ("joint_collision", 7, 1568),
        ("cartesian_collision", 6, 1624),
        ("tau_ext_hat_filtered", 7, 1672),
        ("o_f_ext_hat_k", 6, 1728),
        ("k_f_ext_hat_k", 6, 1776),
        ("o_dp_ee_d", 6, 1824),
        ("o_ddp_o", 3, 1872),
        ("elbow_c", 2, 1896),
        ("delbow_c", 2, 1912),
        ("ddelbow_c", 2, 1928),
        ("o_t_ee_c", 16, 1944),
        ("o_dp_ee_c", 6, 2072),
        ("o_ddp_ee_c", 6, 2120),
        ("theta", 7, 2168),
        ("dtheta", 7, 2224),
    ];

    #[test]
    fn golden_sizes() {
        let mut s = [0u8; ROBOT_STATE_SIZE];
        RobotState::default().encode(&mut s);
        assert_eq!(s.len(), 2373);
        let mut c = [0u8; ROBOT_COMMAND_SIZE];
        RobotCommand::default().encode(&mut c);
        assert_eq!(c.len(), 370);
    }

    #[test]
    fn state_field_table_matches_spec_and_tiles_the_message() {
        assert_eq!(STATE_F64_FIELDS, SPEC_OFFSETS);
        // The fields with the scalars in between cover bytes 8..2280 with no gap or overlap.
        let mut spans: Vec<(usize, usize)> = SPEC_OFFSETS
            .iter()
            .map(|&(_, n, o)| (o, o + 8 * n))
            .collect();
        spans.push((776, 784)); // m_ee
        spans.push((880, 888)); // m_load
        spans.sort();
        let mut at = 8;
        for (start, end) in spans {
            assert_eq!(start, at, "gap or overlap at byte {at}");
            at = end;
        }
        assert_eq!(at, 2280);
    }

    /// Fills every field with a value unique to it and checks it lands at the spec offset.
    #[test]
    fn golden_state_offsets_every_field() {
        let mut s = RobotState {
            message_id: 0x0102_0304_0506_0708,
            ..RobotState::default()
        };
        let mut v = 1.0;
        let mut next = || {
            v += 1.0;
            v
        };
        macro_rules! fill {
            ($($f:ident),+) => {$( for x in s.$f.iter_mut() { *x = next(); } )+};
        }
        fill!(
            o_t_ee,
            o_t_ee_d,
            f_t_ee,
            ee_t_k,
            f_t_ne,
            ne_t_ee,
            i_ee,
            f_x_cee,
            i_load,
            f_x_cload,
            elbow,
            elbow_d,
            tau_j,
            tau_j_d,
            dtau_j,
            q,
            q_d,
            dq,
            dq_d,
            ddq_d,
            joint_contact,
            cartesian_contact,
            joint_collision,
            cartesian_collision,
            tau_ext_hat_filtered,
            o_f_ext_hat_k,
            k_f_ext_hat_k,
            o_dp_ee_d,
            o_ddp_o,
            elbow_c,
            delbow_c,
            ddelbow_c,
            o_t_ee_c,
            o_dp_ee_c,
            o_ddp_ee_c,
            theta,
            dtheta
        );
        s.m_ee = -1.5;
        s.m_load = -2.5;
        s.motion_generator_mode = MotionGeneratorModeState::CartesianVelocity;
        s.controller_mode = ControllerModeState::CartesianImpedance;
        s.errors[25] = true;
        s.reflex_reason[7] = true;
        s.robot_mode = RobotMode::Reflex;
        s.control_command_success_rate = 0.75;
        let mut b = [0u8; ROBOT_STATE_SIZE];
        s.encode(&mut b);

        assert_eq!(&b[0..8], &0x0102_0304_0506_0708u64.to_le_bytes());
        // Values were assigned in spec order starting at 2.0, so field k element i = running count.
        let mut expect = 2.0;
        for &(name, n, off) in SPEC_OFFSETS {
            if name == "i_ee" {
                assert_eq!(f64_at(&b, 776), -1.5, "m_ee @776");
            }
            if name == "i_load" {
                assert_eq!(f64_at(&b, 880), -2.5, "m_load @880");
            }
            for i in 0..n {
                assert_eq!(
                    f64_at(&b, off + 8 * i),
                    expect,
                    "{name}[{i}] @{}",
                    off + 8 * i
                );
                expect += 1.0;
            }
        }
        assert_eq!(b[2280], 4, "motion_generator_mode @2280");
        assert_eq!(b[2281], 1, "controller_mode @2281");
        assert_eq!(b[2282 + 25], 1, "errors[25] @2307");
        assert_eq!(b[2282..2323].iter().map(|&x| x as usize).sum::<usize>(), 1);
        assert_eq!(b[2323 + 7], 1, "reflex_reason[7] @2330");
        assert_eq!(b[2364], 4, "robot_mode @2364");
        assert_eq!(f64_at(&b, 2365), 0.75, "success rate @2365");
        assert_eq!(RobotState::decode(&b).unwrap(), s);
        assert_eq!(s.error_names(), vec!["communication_constraints_violation"]);
        assert_eq!(s.reflex_names(), vec!["cartesian_reflex"]);
    }

    #[test]
    fn golden_command_offsets_every_field() {
        let mut c = RobotCommand {
            message_id: 77,
            ..RobotCommand::default()
        };
        for i in 0..7 {
            c.q_c[i] = 100.0 + i as f64;
            c.dq_c[i] = 200.0 + i as f64;
            c.tau_j_d[i] = 300.0 + i as f64;
        }
        for i in 0..16 {
            c.o_t_ee_c[i] = 400.0 + i as f64;
        }
        for i in 0..6 {
            c.o_dp_ee_c[i] = 500.0 + i as f64;
        }
        c.elbow_c = [600.0, 601.0];
        c.valid_elbow = true;
        c.motion_generation_finished = true;
        let mut b = [0u8; ROBOT_COMMAND_SIZE];
        c.encode(&mut b);
        assert_eq!(&b[0..8], &77u64.to_le_bytes());
        assert_eq!((f64_at(&b, 8), f64_at(&b, 56)), (100.0, 106.0), "q_c @8");
        assert_eq!(
            (f64_at(&b, 64), f64_at(&b, 112)),
            (200.0, 206.0),
            "dq_c @64"
        );
        assert_eq!(
            (f64_at(&b, 120), f64_at(&b, 240)),
            (400.0, 415.0),
            "O_T_EE_c @120"
        );
        assert_eq!(
            (f64_at(&b, 248), f64_at(&b, 288)),
            (500.0, 505.0),
            "O_dP_EE_c @8+240"
        );
        assert_eq!(
            (f64_at(&b, 296), f64_at(&b, 304)),
            (600.0, 601.0),
            "elbow_c @296"
        );
        assert_eq!(b[312], 1, "valid_elbow @8+304");
        assert_eq!(b[313], 1, "motion_generation_finished @8+305");
        assert_eq!(
            (f64_at(&b, 314), f64_at(&b, 362)),
            (300.0, 306.0),
            "tau_J_d @314"
        );
        assert_eq!(RobotCommand::decode(&b).unwrap(), c);
    }

    #[test]
    fn bad_datagrams_are_typed_errors() {
        let mut b = [0u8; ROBOT_STATE_SIZE];
        RobotState::default().encode(&mut b);
        assert_eq!(
            RobotState::decode(&b[..2372]),
            Err(CodecError::WrongSize {
                what: "RobotState",
                expected: 2373,
                got: 2372
            })
        );
        let mut long = b.to_vec();
        long.push(0);
        assert!(matches!(
            RobotState::decode(&long),
            Err(CodecError::WrongSize { got: 2374, .. })
        ));
        let mut bad = b;
        bad[2364] = 9;
        assert_eq!(
            RobotState::decode(&bad),
            Err(CodecError::UnknownEnum {
                what: "RobotMode",
                value: 9
            })
        );
        let mut bad = b;
        bad[2280] = 5;
        assert!(matches!(
            RobotState::decode(&bad),
            Err(CodecError::UnknownEnum {
                what: "MotionGeneratorModeState",
                ..
            })
        ));
        let mut bad = b;
        bad[2290] = 2;
        assert!(matches!(
            RobotState::decode(&bad),
            Err(CodecError::InvalidBool { value: 2, .. })
        ));
        let mut c = [0u8; ROBOT_COMMAND_SIZE];
        RobotCommand::default().encode(&mut c);
        assert!(matches!(
            RobotCommand::decode(&c[..369]),
            Err(CodecError::WrongSize { expected: 370, .. })
        ));
        c[313] = 3;
        assert!(matches!(
            RobotCommand::decode(&c),
            Err(CodecError::InvalidBool { .. })
        ));
    }
}
