//! The mock Franka as FCI, seen by a raw client that writes the bytes itself (no adapter): the
//! handshake, Move's two answers, and the command checks (stale id, NaN, acceleration limit,
//! setter arguments, recovery).

use std::io::{Read, Write};
use std::net::{TcpStream, UdpSocket};
use std::time::Duration;

use farl_hw::franka::protocol::{
    Command, ConnectStatus, ControllerMode, MotionGeneratorMode, MoveDeviation, MoveRequest,
    MoveStatus, Request, Response, RobotCommand, RobotMode, RobotState, SetterStatus,
    ROBOT_COMMAND_SIZE,
};
use farl_hw::mock::{MockConfig, MockFranka, MockMode};

struct Raw {
    tcp: TcpStream,
    udp: UdpSocket,
    /// Where commands go: the mock's UDP address.
    peer: std::net::SocketAddr,
    next: u32,
}

impl Raw {
    fn connect(m: &MockFranka) -> Raw {
        let tcp = TcpStream::connect(m.addr()).unwrap();
        tcp.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let udp = UdpSocket::bind("127.0.0.1:0").unwrap();
        udp.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let port = udp.local_addr().unwrap().port();
        let mut raw = Raw {
            tcp,
            udp,
            peer: m.udp_addr(),
            next: 1,
        };
        let r = raw.call(Request::Connect {
            version: 5,
            udp_port: port,
        });
        assert_eq!(
            r,
            Response::Connect {
                status: ConnectStatus::Success,
                version: 5
            }
        );
        raw
    }

    fn send(&mut self, req: Request) -> u32 {
        let id = self.next;
        self.next += 1;
        self.tcp.write_all(&req.encode(id)).unwrap();
        id
    }

    fn response(&mut self, id: u32) -> Response {
        let mut head = [0u8; 12];
        self.tcp.read_exact(&mut head).unwrap();
        let size = u32::from_le_bytes(head[8..12].try_into().unwrap()) as usize;
        let mut all = head.to_vec();
        all.resize(size, 0);
        self.tcp.read_exact(&mut all[12..]).unwrap();
        let (h, r) = Response::decode(&all).unwrap();
        assert_eq!(h.command_id, id);
        r
    }

    fn call(&mut self, req: Request) -> Response {
        let id = self.send(req);
        self.response(id)
    }

    /// The next state in `mode` (skipping others).
    fn state_in(&mut self, mode: RobotMode) -> RobotState {
        let mut buf = [0u8; 4096];
        loop {
            let n = self.udp.recv(&mut buf).unwrap();
            let s = RobotState::decode(&buf[..n]).unwrap();
            if s.robot_mode == mode {
                return s;
            }
        }
    }

    fn command(&self, id: u64, v: [f64; 6]) {
        let mut buf = [0u8; ROBOT_COMMAND_SIZE];
        RobotCommand {
            message_id: id,
            o_dp_ee_c: v,
            ..RobotCommand::default()
        }
        .encode(&mut buf);
        self.udp.send_to(&buf, self.peer).unwrap();
    }
}

fn start_move(raw: &mut Raw) -> u32 {
    let dev = MoveDeviation {
        translation: 1.0,
        rotation: 1.0,
        elbow: 1.0,
    };
    let id = raw.send(Request::Move(MoveRequest {
        controller_mode: ControllerMode::CartesianImpedance,
        motion_generator_mode: MotionGeneratorMode::CartesianVelocity,
        max_path_deviation: dev,
        max_goal_pose_deviation: dev,
    }));
    assert_eq!(raw.response(id), Response::Move(MoveStatus::MotionStarted));
    id
}

#[test]
fn mock_checks_commands_like_fci() {
    let m = MockFranka::start(MockConfig {
        mode: MockMode::Lockstep,
        ..MockConfig::default()
    })
    .unwrap();
    let mut raw = Raw::connect(&m);

    // NaN in the commanded twist: InputErrorAborted, back to Idle, no reflex.
    let mv = start_move(&mut raw);
    let s = raw.state_in(RobotMode::Move);
    raw.command(s.message_id, [0.0; 6]);
    let s = raw.state_in(RobotMode::Move);
    raw.command(s.message_id - 1, [0.0; 6]); // stale id: ignored and counted
    raw.command(s.message_id, [f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(
        raw.response(mv),
        Response::Move(MoveStatus::InputErrorAborted)
    );
    let idle = raw.state_in(RobotMode::Idle);
    assert!(idle.errors.iter().all(|e| !e));
    assert_eq!(m.stats().stale_id_commands, 1);

    // A velocity step of 0.1 m/s in one millisecond is 100 m/s²: acceleration reflex.
    let mv = start_move(&mut raw);
    let s = raw.state_in(RobotMode::Move);
    raw.command(s.message_id, [0.0; 6]);
    let s = raw.state_in(RobotMode::Move);
    raw.command(s.message_id, [0.1, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(raw.response(mv), Response::Move(MoveStatus::ReflexAborted));
    let r = raw.state_in(RobotMode::Reflex);
    assert_eq!(
        r.reflex_names(),
        vec!["cartesian_motion_generator_velocity_discontinuity"]
    );

    // In Reflex: Move is refused, setters with bad arguments are refused, recovery clears it.
    assert_eq!(
        raw.call(Request::Move(MoveRequest {
            controller_mode: ControllerMode::CartesianImpedance,
            motion_generator_mode: MotionGeneratorMode::CartesianVelocity,
            max_path_deviation: MoveDeviation {
                translation: 1.0,
                rotation: 1.0,
                elbow: 1.0
            },
            max_goal_pose_deviation: MoveDeviation {
                translation: 1.0,
                rotation: 1.0,
                elbow: 1.0
            },
        })),
        Response::Move(MoveStatus::CommandNotPossibleRejected)
    );
    assert_eq!(
        raw.call(Request::SetJointImpedance([f64::NAN; 7])),
        Response::Status(
            Command::SetJointImpedance,
            SetterStatus::InvalidArgumentRejected
        )
    );
    assert_eq!(
        raw.call(Request::AutomaticErrorRecovery),
        Response::Status(Command::AutomaticErrorRecovery, SetterStatus::Success)
    );
    let s = raw.state_in(RobotMode::Idle);
    assert!(s.errors.iter().all(|e| !e));
    assert_eq!(m.stats().reflexes.len(), 1);

    // Joint-position mode is not implemented by the mock: refused, not faked.
    assert_eq!(
        raw.call(Request::Move(MoveRequest {
            controller_mode: ControllerMode::JointImpedance,
            motion_generator_mode: MotionGeneratorMode::JointPosition,
            max_path_deviation: MoveDeviation {
                translation: 1.0,
                rotation: 1.0,
                elbow: 1.0
            },
            max_goal_pose_deviation: MoveDeviation {
                translation: 1.0,
                rotation: 1.0,
                elbow: 1.0
            },
        })),
        Response::Move(MoveStatus::InvalidArgumentRejected)
    );
}
