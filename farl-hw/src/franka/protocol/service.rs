//! The TCP service channel: every message is a 12-byte [`Header`] `{command u32, command_id u32,
//! size u32}` (size counts the header) followed by a body whose length the command fixes.

use super::wire::*;
use super::{wire_enum, CodecError, PROTOCOL_VERSION};

/// Length of the message header.
pub const HEADER_SIZE: usize = 12;

wire_enum!(
    /// Service commands.
    Command: u32 {
        /// Handshake.
        Connect = 0,
        /// Start a motion.
        Move = 1,
        /// Stop the running motion.
        StopMove = 2,
        /// Query the Cartesian limits (not used by this client).
        GetCartesianLimit = 3,
        /// Set contact/collision thresholds.
        SetCollisionBehavior = 4,
        /// Set the joint impedance.
        SetJointImpedance = 5,
        /// Set the Cartesian impedance.
        SetCartesianImpedance = 6,
        /// Toggle hand guiding (not used by this client).
        SetGuidingMode = 7,
        /// Set the stiffness frame (not used by this client).
        SetEEToK = 8,
        /// Set the end-effector frame (not used by this client).
        SetNEToEE = 9,
        /// Set the payload (not used by this client).
        SetLoad = 10,
        /// Set filters (deprecated, not used).
        SetFilters = 11,
        /// Clear a reflex.
        AutomaticErrorRecovery = 12,
        /// Download the model library (not used by this client).
        LoadModelLibrary = 13,
    }
);

wire_enum!(
    /// Status of a Connect response.
    ConnectStatus: u8 {
        /// Versions match.
        Success = 0,
        /// The server speaks another version (carried in the response).
        IncompatibleLibraryVersion = 1,
    }
);

wire_enum!(
    /// Status of a Move response. Move answers twice with the same id: `MotionStarted`, then the
    /// final status.
    MoveStatus: u8 {
        /// The motion finished cleanly.
        Success = 0,
        /// The motion was accepted and is running.
        MotionStarted = 1,
        /// Another command preempted it.
        Preempted = 2,
        /// Not possible in the current robot mode.
        CommandNotPossibleRejected = 3,
        /// The start pose is singular.
        StartAtSingularPoseRejected = 4,
        /// An argument was out of range.
        InvalidArgumentRejected = 5,
        /// A reflex aborted it.
        ReflexAborted = 6,
        /// The emergency/user stop aborted it.
        EmergencyAborted = 7,
        /// A commanded value was invalid (e.g. NaN).
        InputErrorAborted = 8,
        /// Aborted for another reason.
        Aborted = 9,
    }
);

wire_enum!(
    /// Status of StopMove, AutomaticErrorRecovery and setter responses.
    SetterStatus: u8 {
        /// Done.
        Success = 0,
        /// Not possible in the current robot mode.
        CommandNotPossibleRejected = 1,
        /// An argument was out of range.
        InvalidArgumentRejected = 2,
        /// The robot needs manual recovery (e.g. the user stop is still pressed).
        ManualErrorRecoveryRequiredRejected = 3,
        /// A reflex aborted it.
        ReflexAborted = 4,
        /// The emergency stop aborted it.
        EmergencyAborted = 5,
        /// Aborted for another reason.
        Aborted = 6,
    }
);

wire_enum!(
    /// Controller of a Move request.
    ControllerMode: u32 {
        /// Joint impedance.
        JointImpedance = 0,
        /// Cartesian impedance.
        CartesianImpedance = 1,
        /// Torques from the client.
        ExternalController = 2,
    }
);

wire_enum!(
    /// Motion generator of a Move request (numbered differently from the state's, see
    /// [`super::MotionGeneratorModeState`]).
    MotionGeneratorMode: u32 {
        /// Joint positions.
        JointPosition = 0,
        /// Joint velocities.
        JointVelocity = 1,
        /// Cartesian pose.
        CartesianPosition = 2,
        /// Cartesian twist.
        CartesianVelocity = 3,
    }
);

/// The 12-byte header of every service message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// Which command this message is (or answers).
    pub command: Command,
    /// Matches a response to its request.
    pub command_id: u32,
    /// Length of the whole message, header included.
    pub size: u32,
}

impl Header {
    /// Decodes and checks a header (command known, size at least a header).
    pub fn decode(buf: &[u8]) -> Result<Header, CodecError> {
        if buf.len() < HEADER_SIZE {
            return Err(CodecError::WrongSize {
                what: "message header",
                expected: HEADER_SIZE,
                got: buf.len(),
            });
        }
        let command = Command::from_wire(get_u32(buf, 0))?;
        let size = get_u32(buf, 8);
        if (size as usize) < HEADER_SIZE {
            return Err(CodecError::WrongSize {
                what: "message size field",
                expected: HEADER_SIZE,
                got: size as usize,
            });
        }
        Ok(Header {
            command,
            command_id: get_u32(buf, 4),
            size,
        })
    }

    fn encode(&self, buf: &mut [u8]) {
        put_u32(buf, 0, self.command.to_wire());
        put_u32(buf, 4, self.command_id);
        put_u32(buf, 8, self.size);
    }
}

/// A (translation m, rotation rad, elbow rad) deviation bound of a Move request.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MoveDeviation {
    /// Translation, m.
    pub translation: f64,
    /// Rotation, rad.
    pub rotation: f64,
    /// Elbow, rad.
    pub elbow: f64,
}

/// Body of a Move request.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MoveRequest {
    /// Which controller tracks the motion.
    pub controller_mode: ControllerMode,
    /// What the client streams.
    pub motion_generator_mode: MotionGeneratorMode,
    /// Abort when the path deviates more than this.
    pub max_path_deviation: MoveDeviation,
    /// Abort when the goal pose deviates more than this.
    pub max_goal_pose_deviation: MoveDeviation,
}

/// Contact and collision thresholds (N·m per joint, N / N·m per Cartesian axis).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CollisionBehavior {
    /// Lower joint torque thresholds while accelerating.
    pub lower_torque_thresholds_acceleration: [f64; 7],
    /// Upper joint torque thresholds while accelerating.
    pub upper_torque_thresholds_acceleration: [f64; 7],
    /// Lower joint torque thresholds at constant velocity.
    pub lower_torque_thresholds_nominal: [f64; 7],
    /// Upper joint torque thresholds at constant velocity.
    pub upper_torque_thresholds_nominal: [f64; 7],
    /// Lower Cartesian force thresholds while accelerating.
    pub lower_force_thresholds_acceleration: [f64; 6],
    /// Upper Cartesian force thresholds while accelerating.
    pub upper_force_thresholds_acceleration: [f64; 6],
    /// Lower Cartesian force thresholds at constant velocity.
    pub lower_force_thresholds_nominal: [f64; 6],
    /// Upper Cartesian force thresholds at constant velocity.
    pub upper_force_thresholds_nominal: [f64; 6],
}

/// A client-to-robot service request (the subset this client sends; other commands decode to an
/// error naming them).
#[derive(Clone, Debug, PartialEq)]
pub enum Request {
    /// Handshake with the client's protocol version and UDP port.
    Connect {
        /// Client protocol version.
        version: u16,
        /// UDP port the client receives states on.
        udp_port: u16,
    },
    /// Start a motion.
    Move(MoveRequest),
    /// Stop the running motion.
    StopMove,
    /// Set contact/collision thresholds (boxed: it is by far the largest request).
    SetCollisionBehavior(Box<CollisionBehavior>),
    /// Joint stiffness, N·m/rad.
    SetJointImpedance([f64; 7]),
    /// Cartesian stiffness (3 translational N/m, 3 rotational N·m/rad).
    SetCartesianImpedance([f64; 6]),
    /// Clear a reflex.
    AutomaticErrorRecovery,
}

/// A robot-to-client service response.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Response {
    /// Answer to Connect, with the server's version.
    Connect {
        /// Whether versions match.
        status: ConnectStatus,
        /// Server protocol version.
        version: u16,
    },
    /// Answer to Move (sent twice: MotionStarted, then the final status).
    Move(MoveStatus),
    /// Answer to StopMove, AutomaticErrorRecovery or a setter (the header names which).
    Status(Command, SetterStatus),
}

impl Request {
    /// The command this request carries.
    pub fn command(&self) -> Command {
        match self {
            Request::Connect { .. } => Command::Connect,
            Request::Move(_) => Command::Move,
            Request::StopMove => Command::StopMove,
            Request::SetCollisionBehavior(_) => Command::SetCollisionBehavior,
            Request::SetJointImpedance(_) => Command::SetJointImpedance,
            Request::SetCartesianImpedance(_) => Command::SetCartesianImpedance,
            Request::AutomaticErrorRecovery => Command::AutomaticErrorRecovery,
        }
    }

    /// Total encoded length (header included) of a request of `command`, or None for commands
    /// this codec does not carry.
    pub fn size_of(command: Command) -> Option<usize> {
        Some(match command {
            Command::Connect => 16,
            Command::Move => 68,
            Command::StopMove | Command::AutomaticErrorRecovery => 12,
            Command::SetCollisionBehavior => 428,
            Command::SetJointImpedance => 68,
            Command::SetCartesianImpedance => 60,
            _ => return None,
        })
    }

    /// Encodes the request with its header.
    pub fn encode(&self, command_id: u32) -> Vec<u8> {
        let command = self.command();
        let size = Request::size_of(command).expect("every Request variant has a size");
        let mut buf = vec![0u8; size];
        Header {
            command,
            command_id,
            size: size as u32,
        }
        .encode(&mut buf);
        match self {
            Request::Connect { version, udp_port } => {
                put_u16(&mut buf, 12, *version);
                put_u16(&mut buf, 14, *udp_port);
            }
            Request::Move(m) => {
                put_u32(&mut buf, 12, m.controller_mode.to_wire());
                put_u32(&mut buf, 16, m.motion_generator_mode.to_wire());
                put_deviation(&mut buf, 20, &m.max_path_deviation);
                put_deviation(&mut buf, 44, &m.max_goal_pose_deviation);
            }
            Request::StopMove | Request::AutomaticErrorRecovery => {}
            Request::SetCollisionBehavior(c) => {
                put_f64s(&mut buf, 12, &c.lower_torque_thresholds_acceleration);
                put_f64s(&mut buf, 68, &c.upper_torque_thresholds_acceleration);
                put_f64s(&mut buf, 124, &c.lower_torque_thresholds_nominal);
                put_f64s(&mut buf, 180, &c.upper_torque_thresholds_nominal);
                put_f64s(&mut buf, 236, &c.lower_force_thresholds_acceleration);
                put_f64s(&mut buf, 284, &c.upper_force_thresholds_acceleration);
                put_f64s(&mut buf, 332, &c.lower_force_thresholds_nominal);
                put_f64s(&mut buf, 380, &c.upper_force_thresholds_nominal);
            }
            Request::SetJointImpedance(k) => put_f64s(&mut buf, 12, k),
            Request::SetCartesianImpedance(k) => put_f64s(&mut buf, 12, k),
        }
        buf
    }

    /// Decodes a whole request message (header included).
    pub fn decode(buf: &[u8]) -> Result<(Header, Request), CodecError> {
        let header = Header::decode(buf)?;
        let expected = Request::size_of(header.command).ok_or(CodecError::Unexpected(
            "request for a command this server does not carry",
        ))?;
        check_size("request", expected, header.size as usize)?;
        check_size("request", expected, buf.len())?;
        let req = match header.command {
            Command::Connect => Request::Connect {
                version: get_u16(buf, 12),
                udp_port: get_u16(buf, 14),
            },
            Command::Move => Request::Move(MoveRequest {
                controller_mode: ControllerMode::from_wire(get_u32(buf, 12))?,
                motion_generator_mode: MotionGeneratorMode::from_wire(get_u32(buf, 16))?,
                max_path_deviation: get_deviation(buf, 20),
                max_goal_pose_deviation: get_deviation(buf, 44),
            }),
            Command::StopMove => Request::StopMove,
            Command::AutomaticErrorRecovery => Request::AutomaticErrorRecovery,
            Command::SetCollisionBehavior => {
                Request::SetCollisionBehavior(Box::new(CollisionBehavior {
                    lower_torque_thresholds_acceleration: get_f64s(buf, 12),
                    upper_torque_thresholds_acceleration: get_f64s(buf, 68),
                    lower_torque_thresholds_nominal: get_f64s(buf, 124),
                    upper_torque_thresholds_nominal: get_f64s(buf, 180),
                    lower_force_thresholds_acceleration: get_f64s(buf, 236),
                    upper_force_thresholds_acceleration: get_f64s(buf, 284),
                    lower_force_thresholds_nominal: get_f64s(buf, 332),
                    upper_force_thresholds_nominal: get_f64s(buf, 380),
                }))
            }
            Command::SetJointImpedance => Request::SetJointImpedance(get_f64s(buf, 12)),
            Command::SetCartesianImpedance => Request::SetCartesianImpedance(get_f64s(buf, 12)),
            _ => unreachable!("size_of returned None above"),
        };
        Ok((header, req))
    }
}

impl Response {
    /// For a Connect response: Ok when the server accepted and speaks [`PROTOCOL_VERSION`],
    /// [`CodecError::VersionMismatch`] otherwise.
    pub fn check_connect(&self) -> Result<(), CodecError> {
        match *self {
            Response::Connect {
                status: ConnectStatus::Success,
                version: PROTOCOL_VERSION,
            } => Ok(()),
            Response::Connect { version, .. } => Err(CodecError::VersionMismatch {
                peer: version,
                ours: PROTOCOL_VERSION,
            }),
            _ => Err(CodecError::Unexpected("expected a Connect response")),
        }
    }

    /// Total encoded length of a response to `command` (header included).
    pub fn size_of(command: Command) -> usize {
        match command {
            Command::Connect => 15,
            _ => 13,
        }
    }

    /// Encodes the response to request `command_id` of `command`. `Status` carries its command;
    /// the others imply it.
    pub fn encode(&self, command_id: u32) -> Vec<u8> {
        let command = match self {
            Response::Connect { .. } => Command::Connect,
            Response::Move(_) => Command::Move,
            Response::Status(c, _) => *c,
        };
        let size = Response::size_of(command);
        let mut buf = vec![0u8; size];
        Header {
            command,
            command_id,
            size: size as u32,
        }
        .encode(&mut buf);
        match self {
            Response::Connect { status, version } => {
                put_u8(&mut buf, 12, status.to_wire());
                put_u16(&mut buf, 13, *version);
            }
            Response::Move(s) => put_u8(&mut buf, 12, s.to_wire()),
            Response::Status(_, s) => put_u8(&mut buf, 12, s.to_wire()),
        }
        buf
    }

    /// Decodes a whole response message (header included). Does not allocate, so the real-time
    /// loop may call it.
    pub fn decode(buf: &[u8]) -> Result<(Header, Response), CodecError> {
        let header = Header::decode(buf)?;
        let expected = Response::size_of(header.command);
        check_size("response", expected, header.size as usize)?;
        check_size("response", expected, buf.len())?;
        let resp = match header.command {
            Command::Connect => Response::Connect {
                status: ConnectStatus::from_wire(get_u8(buf, 12))?,
                version: get_u16(buf, 13),
            },
            Command::Move => Response::Move(MoveStatus::from_wire(get_u8(buf, 12))?),
            other => Response::Status(other, SetterStatus::from_wire(get_u8(buf, 12))?),
        };
        Ok((header, resp))
    }
}

fn check_size(what: &'static str, expected: usize, got: usize) -> Result<(), CodecError> {
    if expected != got {
        return Err(CodecError::WrongSize {
            what,
            expected,
            got,
        });
    }
    Ok(())
}

fn put_deviation(buf: &mut [u8], off: usize, d: &MoveDeviation) {
    put_f64(buf, off, d.translation);
    put_f64(buf, off + 8, d.rotation);
    put_f64(buf, off + 16, d.elbow);
}

fn get_deviation(buf: &[u8], off: usize) -> MoveDeviation {
    MoveDeviation {
        translation: get_f64(buf, off),
        rotation: get_f64(buf, off + 8),
        elbow: get_f64(buf, off + 16),
    }
}

/// Incremental reader of service frames from a byte stream, with a fixed buffer so the
/// real-time loop can poll a non-blocking socket without allocating.
pub struct FrameReader {
    buf: [u8; 512],
    len: usize,
}

impl Default for FrameReader {
    fn default() -> Self {
        Self {
            buf: [0; 512],
            len: 0,
        }
    }
}

/// What one [`FrameReader::poll`] found.
#[derive(Debug)]
pub enum Poll {
    /// A whole frame of this length sits at the start of the buffer ([`FrameReader::frame`]).
    Frame(usize),
    /// Nothing complete yet.
    Pending,
    /// The peer closed the connection.
    Closed,
}

impl FrameReader {
    /// Reads what is available. With a blocking stream this blocks until a byte arrives; with a
    /// non-blocking one `WouldBlock` becomes [`Poll::Pending`].
    pub fn poll(&mut self, stream: &mut impl std::io::Read) -> std::io::Result<Poll> {
        loop {
            if let Some(n) = self.complete()? {
                return Ok(Poll::Frame(n));
            }
            let want = self.wanted();
            match stream.read(&mut self.buf[self.len..want]) {
                Ok(0) => return Ok(Poll::Closed),
                Ok(n) => self.len += n,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(Poll::Pending),
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(e),
            }
        }
    }

    /// The bytes of the frame [`FrameReader::poll`] reported.
    pub fn frame(&self, n: usize) -> &[u8] {
        &self.buf[..n]
    }

    /// Drops the frame of length `n` from the buffer.
    pub fn consume(&mut self, n: usize) {
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
    }

    fn declared_size(&self) -> Option<usize> {
        (self.len >= HEADER_SIZE).then(|| get_u32(&self.buf, 8) as usize)
    }

    fn wanted(&self) -> usize {
        // Never read past the current frame, so frames stay aligned at the buffer start.
        match self.declared_size() {
            Some(size) => size.clamp(HEADER_SIZE, self.buf.len()),
            None => HEADER_SIZE,
        }
    }

    fn complete(&self) -> std::io::Result<Option<usize>> {
        match self.declared_size() {
            Some(size) if !(HEADER_SIZE..=self.buf.len()).contains(&size) => {
                Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!("service frame declares {size} bytes (allowed 12..=512)"),
                ))
            }
            Some(size) if self.len >= size => Ok(Some(size)),
            _ => Ok(None),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dev(t: f64) -> MoveDeviation {
        MoveDeviation {
            translation: t,
            rotation: t + 1.0,
            elbow: t + 2.0,
        }
    }

    fn sample_requests() -> Vec<Request> {
        let mut cb = CollisionBehavior {
            lower_torque_thresholds_acceleration: [0.0; 7],
            upper_torque_thresholds_acceleration: [0.0; 7],
            lower_torque_thresholds_nominal: [0.0; 7],
            upper_torque_thresholds_nominal: [0.0; 7],
            lower_force_thresholds_acceleration: [0.0; 6],
            upper_force_thresholds_acceleration: [0.0; 6],
            lower_force_thresholds_nominal: [0.0; 6],
            upper_force_thresholds_nominal: [0.0; 6],
        };
        for i in 0..7 {
            cb.lower_torque_thresholds_acceleration[i] = 1.0 + i as f64;
            cb.upper_torque_thresholds_acceleration[i] = 10.0 + i as f64;
            cb.lower_torque_thresholds_nominal[i] = 20.0 + i as f64;
            cb.upper_torque_thresholds_nominal[i] = 30.0 + i as f64;
        }
        for i in 0..6 {
            cb.lower_force_thresholds_acceleration[i] = 40.0 + i as f64;
            cb.upper_force_thresholds_acceleration[i] = 50.0 + i as f64;
            cb.lower_force_thresholds_nominal[i] = 60.0 + i as f64;
            cb.upper_force_thresholds_nominal[i] = 70.0 + i as f64;
        }
        vec![
            Request::Connect {
                version: PROTOCOL_VERSION,
                udp_port: 40_001,
            },
            Request::Move(MoveRequest {
                controller_mode: ControllerMode::CartesianImpedance,
                motion_generator_mode: MotionGeneratorMode::CartesianVelocity,
                max_path_deviation: dev(0.1),
                max_goal_pose_deviation: dev(0.2),
            }),
            Request::StopMove,
            Request::SetCollisionBehavior(Box::new(cb)),
            Request::SetJointImpedance([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]),
            Request::SetCartesianImpedance([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
            Request::AutomaticErrorRecovery,
        ]
    }

    #[test]
    fn golden_request_sizes() {
        let sizes: Vec<(Command, usize)> = sample_requests()
            .iter()
            .map(|r| (r.command(), r.encode(7).len()))
            .collect();
        assert_eq!(
            sizes,
            vec![
                (Command::Connect, 16),
                (Command::Move, 68),
                (Command::StopMove, 12),
                (Command::SetCollisionBehavior, 428),
                (Command::SetJointImpedance, 68),
                (Command::SetCartesianImpedance, 60),
                (Command::AutomaticErrorRecovery, 12),
            ]
        );
    }

    #[test]
    fn golden_response_sizes() {
        let connect = Response::Connect {
            status: ConnectStatus::Success,
            version: 5,
        };
        assert_eq!(connect.encode(1).len(), 15);
        assert_eq!(
            Response::Move(MoveStatus::MotionStarted).encode(1).len(),
            13
        );
        for c in [
            Command::StopMove,
            Command::SetCollisionBehavior,
            Command::SetJointImpedance,
            Command::SetCartesianImpedance,
            Command::AutomaticErrorRecovery,
        ] {
            assert_eq!(
                Response::Status(c, SetterStatus::Success).encode(1).len(),
                13
            );
        }
    }

    #[test]
    fn golden_offsets_header_connect_move() {
        let b = sample_requests()[0].encode(0xA1B2_C3D4);
        assert_eq!(&b[0..4], &0u32.to_le_bytes(), "command @0");
        assert_eq!(&b[4..8], &0xA1B2_C3D4u32.to_le_bytes(), "command_id @4");
        assert_eq!(&b[8..12], &16u32.to_le_bytes(), "size @8");
        assert_eq!(&b[12..14], &5u16.to_le_bytes(), "version @12");
        assert_eq!(&b[14..16], &40_001u16.to_le_bytes(), "udp_port @14");

        let m = sample_requests()[1].encode(3);
        assert_eq!(&m[0..4], &1u32.to_le_bytes());
        assert_eq!(
            &m[12..16],
            &1u32.to_le_bytes(),
            "controller_mode @12 = CartImp"
        );
        assert_eq!(
            &m[16..20],
            &3u32.to_le_bytes(),
            "motion_generator_mode @16 = CartVel"
        );
        let f = |o: usize| f64::from_le_bytes(m[o..o + 8].try_into().unwrap());
        assert_eq!(
            [f(20), f(28), f(36), f(44), f(52), f(60)],
            [0.1, 1.1, 2.1, 0.2, 1.2, 2.2]
        );

        let r = Response::Connect {
            status: ConnectStatus::IncompatibleLibraryVersion,
            version: 0x0409,
        }
        .encode(9);
        assert_eq!(r[12], 1, "status @12");
        assert_eq!(&r[13..15], &0x0409u16.to_le_bytes(), "version @13");
        let mv = Response::Move(MoveStatus::ReflexAborted).encode(9);
        assert_eq!(mv[12], 6, "move status @12");
    }

    #[test]
    fn golden_offsets_setters() {
        let reqs = sample_requests();
        let cb = reqs[3].encode(1);
        let f = |b: &[u8], o: usize| f64::from_le_bytes(b[o..o + 8].try_into().unwrap());
        for (off, first) in [
            (12, 1.0),
            (68, 10.0),
            (124, 20.0),
            (180, 30.0),
            (236, 40.0),
            (284, 50.0),
            (332, 60.0),
            (380, 70.0),
        ] {
            assert_eq!(f(&cb, off), first, "collision behavior field @{off}");
        }
        assert_eq!(f(&cb, 420), 75.0, "last force threshold ends the message");
        let ji = reqs[4].encode(1);
        assert_eq!((f(&ji, 12), f(&ji, 60)), (1.0, 7.0));
        let ci = reqs[5].encode(1);
        assert_eq!((f(&ci, 12), f(&ci, 52)), (1.0, 6.0));
    }

    #[test]
    fn requests_and_responses_round_trip() {
        for (i, r) in sample_requests().into_iter().enumerate() {
            let (h, back) = Request::decode(&r.encode(i as u32)).unwrap();
            assert_eq!(back, r);
            assert_eq!(h.command_id, i as u32);
        }
        for status in MoveStatus::ALL {
            let (_, back) = Response::decode(&Response::Move(*status).encode(4)).unwrap();
            assert_eq!(back, Response::Move(*status));
        }
    }

    #[test]
    fn wrong_sizes_and_unknown_values_are_typed_errors() {
        let mut m = sample_requests()[1].encode(1);
        m.pop();
        assert!(matches!(
            Request::decode(&m),
            Err(CodecError::WrongSize {
                expected: 68,
                got: 67,
                ..
            })
        ));
        let mut bad_cmd = Request::StopMove.encode(1);
        bad_cmd[0] = 99;
        assert_eq!(
            Request::decode(&bad_cmd),
            Err(CodecError::UnknownEnum {
                what: "Command",
                value: 99
            })
        );
        let mut bad_status = Response::Move(MoveStatus::Success).encode(1);
        bad_status[12] = 42;
        assert_eq!(
            Response::decode(&bad_status),
            Err(CodecError::UnknownEnum {
                what: "MoveStatus",
                value: 42
            })
        );
        let mut bad_mode = sample_requests()[1].encode(1);
        bad_mode[16] = 7;
        assert!(matches!(
            Request::decode(&bad_mode),
            Err(CodecError::UnknownEnum {
                what: "MotionGeneratorMode",
                ..
            })
        ));
        assert!(matches!(
            Header::decode(&[0u8; 5]),
            Err(CodecError::WrongSize {
                expected: 12,
                got: 5,
                ..
            })
        ));
    }

    #[test]
    fn version_mismatch_is_a_typed_error() {
        let ok = Response::Connect {
            status: ConnectStatus::Success,
            version: 5,
        };
        assert_eq!(ok.check_connect(), Ok(()));
        for (status, version) in [
            (ConnectStatus::IncompatibleLibraryVersion, 4),
            (ConnectStatus::Success, 6),
        ] {
            let r = Response::Connect { status, version };
            assert_eq!(
                r.check_connect(),
                Err(CodecError::VersionMismatch {
                    peer: version,
                    ours: 5
                })
            );
            let e: farl_core::RobotError = r.check_connect().unwrap_err().into();
            assert_eq!(
                e,
                farl_core::RobotError::IncompatibleVersion {
                    server: version,
                    client: 5
                }
            );
        }
    }

    #[test]
    fn frame_reader_splits_a_byte_stream() {
        let mut bytes = Response::Move(MoveStatus::MotionStarted).encode(1);
        bytes.extend(Response::Move(MoveStatus::Success).encode(1));
        let mut cursor = std::io::Cursor::new(bytes);
        let mut reader = FrameReader::default();
        let mut seen = Vec::new();
        while let Poll::Frame(n) = reader.poll(&mut cursor).unwrap() {
            seen.push(Response::decode(reader.frame(n)).unwrap().1);
            reader.consume(n);
        }
        assert_eq!(
            seen,
            vec![
                Response::Move(MoveStatus::MotionStarted),
                Response::Move(MoveStatus::Success)
            ]
        );
    }
}
