//! Property tests of the FCI codec: every request, response and command decodes to what was
//! encoded; a frame split at any points reads back whole; and any bytes decode or are refused
//! without a panic.

use farl_hw::franka::protocol::service::{FrameReader, Poll};
use farl_hw::franka::protocol::{
    ControllerMode, Header, MotionGeneratorMode, MoveDeviation, MoveRequest, Request, Response,
    RobotCommand, RobotState, ROBOT_COMMAND_SIZE,
};
use proptest::prelude::*;

fn finite() -> std::ops::Range<f64> {
    -1e6f64..1e6
}

fn request() -> impl Strategy<Value = Request> {
    let deviation = || {
        (finite(), finite(), finite()).prop_map(|(t, r, e)| MoveDeviation {
            translation: t,
            rotation: r,
            elbow: e,
        })
    };
    let controller = prop::sample::select(ControllerMode::ALL.to_vec());
    let generator = prop::sample::select(MotionGeneratorMode::ALL.to_vec());
    prop_oneof![
        (any::<u16>(), any::<u16>())
            .prop_map(|(version, udp_port)| Request::Connect { version, udp_port }),
        (controller, generator, deviation(), deviation()).prop_map(|(c, g, p, goal)| {
            Request::Move(MoveRequest {
                controller_mode: c,
                motion_generator_mode: g,
                max_path_deviation: p,
                max_goal_pose_deviation: goal,
            })
        }),
        Just(Request::StopMove),
        Just(Request::AutomaticErrorRecovery),
        prop::array::uniform7(finite()).prop_map(Request::SetJointImpedance),
        prop::array::uniform6(finite()).prop_map(Request::SetCartesianImpedance),
    ]
}

fn command() -> impl Strategy<Value = RobotCommand> {
    (
        any::<u64>(),
        prop::array::uniform7(finite()),
        prop::array::uniform6(finite()),
    )
        .prop_map(|(id, q, twist)| RobotCommand {
            message_id: id,
            q_c: q,
            o_dp_ee_c: twist,
            ..RobotCommand::default()
        })
}

proptest! {
    #[test]
    fn requests_round_trip(r in request(), id in any::<u32>()) {
        let (h, back) = Request::decode(&r.encode(id)).unwrap();
        prop_assert_eq!(h.command_id, id);
        prop_assert_eq!(back, r);
    }

    #[test]
    fn move_responses_round_trip(id in any::<u32>(), status in prop::sample::select(
        farl_hw::franka::protocol::MoveStatus::ALL.to_vec())) {
        let r = Response::Move(status);
        let (h, back) = Response::decode(&r.encode(id)).unwrap();
        prop_assert_eq!((h.command_id, back), (id, r));
    }

    #[test]
    fn commands_round_trip(c in command()) {
        let mut buf = [0u8; ROBOT_COMMAND_SIZE];
        c.encode(&mut buf);
        prop_assert_eq!(RobotCommand::decode(&buf).unwrap(), c);
    }

    #[test]
    fn a_stream_split_anywhere_reads_back_every_frame(
        reqs in prop::collection::vec(request(), 1..6),
        cuts in prop::collection::vec(1usize..40, 1..30),
    ) {
        let stream: Vec<u8> = reqs.iter().enumerate().flat_map(|(i, r)| r.encode(i as u32)).collect();
        // Deliver the stream in pieces of the given sizes, polling after each.
        let mut reader = FrameReader::default();
        let mut seen = Vec::new();
        let (mut at, mut cut) = (0, cuts.iter().cycle());
        while at < stream.len() {
            let n = (*cut.next().unwrap()).min(stream.len() - at);
            let mut piece = std::io::Cursor::new(&stream[at..at + n]);
            at += n;
            while let Ok(Poll::Frame(len)) = reader.poll(&mut piece) {
                seen.push(Request::decode(reader.frame(len)).unwrap().1);
                reader.consume(len);
            }
        }
        prop_assert_eq!(seen, reqs);
    }

    #[test]
    fn any_bytes_decode_or_are_refused(bytes in prop::collection::vec(any::<u8>(), 0..3000)) {
        let _ = Header::decode(&bytes);
        let _ = Request::decode(&bytes);
        let _ = Response::decode(&bytes);
        let _ = RobotState::decode(&bytes);
        let _ = RobotCommand::decode(&bytes);
    }
}
