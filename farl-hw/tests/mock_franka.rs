//! The `franka` adapter against the mock Franka on loopback. Assertions about
//! ids and limits use the deterministic lockstep mode; the one free-running test only checks
//! what a loaded machine cannot break. Every test is bounded in time.

use std::net::UdpSocket;
use std::time::{Duration, Instant};

use farl_core::{CartesianVelocityConfig, MotionHandle, Robot, RobotError, Twist};
use farl_hw::franka::protocol::{MoveStatus, RobotCommand, ROBOT_COMMAND_SIZE};
use farl_hw::franka::{Franka, FrankaConfig};
use farl_hw::kinematics::panda_limits;
use farl_hw::mock::{Burst, Faults, MockConfig, MockFranka, MockMode, MockStats};

fn mock(mode: MockMode, faults: Faults, seed: u64) -> MockFranka {
    MockFranka::start(MockConfig {
        mode,
        faults,
        seed,
        ..MockConfig::default()
    })
    .expect("mock starts")
}

fn connect(m: &MockFranka) -> Franka {
    let mut r = Franka::new(FrankaConfig {
        addr: m.addr().to_string(),
        ..FrankaConfig::default()
    });
    r.connect().expect("handshake");
    r
}

/// Lets the motion run `ms` milliseconds of robot time (or until it ends / 20 s pass).
fn run_for(robot: &mut Franka, motion: &dyn MotionHandle, ms: u64) {
    let t0 = robot.read_state().expect("state").time;
    let wall = Instant::now();
    while wall.elapsed() < Duration::from_secs(20) && motion.poll_error().is_none() {
        match robot.read_state() {
            Ok(s) if s.time - t0 >= ms as f64 * 1e-3 => return,
            Ok(_) => std::thread::sleep(Duration::from_micros(300)),
            Err(_) => return,
        }
    }
}

fn finish(mut motion: Box<dyn MotionHandle>) -> Result<(), RobotError> {
    motion.stop()?;
    motion.join()
}

fn assert_within_limits(s: &MockStats) {
    let l = panda_limits();
    let p = s.peaks;
    assert!(
        p.velocity[0] <= l.max_linear_velocity && p.velocity[1] <= l.max_angular_velocity,
        "{p:?}"
    );
    assert!(
        p.acceleration[0] <= l.max_linear_acceleration
            && p.acceleration[1] <= l.max_angular_acceleration,
        "{p:?}"
    );
    assert!(
        p.jerk[0] <= l.max_linear_jerk && p.jerk[1] <= l.max_angular_jerk,
        "{p:?}"
    );
}

#[test]
fn commands_echo_the_newest_id_despite_reordered_and_duplicated_states() {
    let faults = Faults {
        reorder_prob: 0.2,
        duplicate_prob: 0.2,
        ..Faults::default()
    };
    let m = mock(MockMode::Lockstep, faults, 1);
    let mut robot = connect(&m);
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    motion.set_target(Twist::linear(0.05, 0.0, 0.0)).unwrap();
    run_for(&mut robot, motion.as_ref(), 600);
    finish(motion).expect("motion finishes cleanly");
    let s = m.stats();
    assert_eq!(s.stale_id_commands, 0, "{s:?}");
    assert!(s.commands_applied > 300, "{s:?}");
    // Reordered states cost a tick each (the held state has no answer), duplicates cost nothing.
    assert!(s.lost_commands > 0 && s.max_consecutive_lost < 5, "{s:?}");
    assert_eq!(
        (s.motions_finished, s.last_move_status),
        (1, Some(MoveStatus::Success))
    );
    assert!(
        robot.read_state().unwrap().ee_pose.translation.x > 0.307 + 0.01,
        "the arm moved +x"
    );
}

#[test]
fn nothing_is_sent_while_idle() {
    let m = mock(MockMode::Lockstep, Faults::default(), 2);
    let mut robot = connect(&m);
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(m.stats().commands_received, 0, "commands before any motion");
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    run_for(&mut robot, motion.as_ref(), 100);
    finish(motion).unwrap();
    let after = m.stats().commands_received;
    std::thread::sleep(Duration::from_millis(100));
    let s = m.stats();
    assert_eq!(s.commands_while_idle, 0, "{s:?}");
    assert_eq!(
        s.commands_received, after,
        "commands after the motion finished"
    );
    assert!(
        s.states_sent > after + 10,
        "the robot keeps streaming while idle: {s:?}"
    );
}

#[test]
fn five_hz_step_changes_never_exceed_the_limits() {
    let m = mock(MockMode::Lockstep, Faults::default(), 3);
    let mut robot = connect(&m);
    // A user envelope at the hardware limits, so the rate limiter and not the envelope is tested.
    let cfg = CartesianVelocityConfig {
        max_linear_speed: 1.7,
        max_angular_speed: 2.5,
        workspace_min: nalgebra::Vector3::new(-2.0, -2.0, -2.0),
        workspace_max: nalgebra::Vector3::new(2.0, 2.0, 2.0),
        ..CartesianVelocityConfig::default()
    };
    let motion = robot.start_cartesian_velocity(&cfg).unwrap();
    let targets = [
        Twist::linear(0.3, 0.0, 0.0),
        Twist::linear(-0.3, 0.1, 0.0),
        Twist {
            linear: nalgebra::Vector3::new(0.0, -0.1, 0.1),
            angular: nalgebra::Vector3::new(0.0, 0.0, 0.8),
        },
        Twist {
            linear: nalgebra::Vector3::zeros(),
            angular: nalgebra::Vector3::new(0.0, 0.0, -0.8),
        },
        Twist::linear(0.0, 0.0, -0.2),
    ];
    for t in targets {
        motion.set_target(t).unwrap();
        run_for(&mut robot, motion.as_ref(), 200);
    }
    finish(motion).expect("no reflex");
    let s = m.stats();
    assert!(s.reflexes.is_empty(), "{s:?}");
    assert_within_limits(&s);
    assert!(
        s.peaks.acceleration[0] > 5.0,
        "the steps were actually aggressive: {:?}",
        s.peaks
    );
}

#[test]
fn nan_targets_are_refused_before_the_wire() {
    let m = mock(MockMode::Lockstep, Faults::default(), 4);
    let mut robot = connect(&m);
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    motion.set_target(Twist::linear(0.05, 0.0, 0.0)).unwrap();
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let e = motion.set_target(Twist::linear(0.0, bad, 0.0)).unwrap_err();
        assert!(matches!(e, RobotError::InvalidCommand(_)), "{e}");
    }
    run_for(&mut robot, motion.as_ref(), 100);
    finish(motion).unwrap();
    assert_eq!(m.stats().last_move_status, Some(MoveStatus::Success));
}

#[test]
fn ten_percent_drops_and_short_bursts_still_complete() {
    let faults = Faults {
        state_drop_prob: 0.1,
        command_drop_prob: 0.1,
        state_bursts: vec![Burst { at: 200, len: 15 }],
        command_bursts: vec![Burst { at: 500, len: 15 }],
        ..Faults::default()
    };
    let m = mock(MockMode::Lockstep, faults, 5);
    let mut robot = connect(&m);
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    motion.set_target(Twist::linear(0.0, 0.05, 0.0)).unwrap();
    run_for(&mut robot, motion.as_ref(), 800);
    finish(motion).expect("motion completes under loss");
    let s = m.stats();
    assert!(s.lost_commands > 100, "{s:?}");
    assert!((15..20).contains(&s.max_consecutive_lost), "{s:?}");
    assert_eq!(s.stale_id_commands, 0);
    assert_within_limits(&s);
}

#[test]
fn random_bursts_and_delays_stay_separate_and_bounded() {
    let faults = Faults {
        random_burst_prob: 0.02,
        random_burst_len: 12,
        delay_us: 50,
        ..Faults::default()
    };
    let m = mock(MockMode::Lockstep, faults, 16);
    let mut robot = connect(&m);
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    motion.set_target(Twist::linear(0.0, 0.0, 0.03)).unwrap();
    run_for(&mut robot, motion.as_ref(), 800);
    finish(motion).expect("bursts of 12 are survivable");
    let s = m.stats();
    assert_eq!(s.max_consecutive_lost, 12, "{s:?}");
    assert!(
        s.lost_commands >= 24 && s.lost_commands.is_multiple_of(12),
        "{s:?}"
    );
}

#[test]
fn a_burst_of_twenty_is_the_communication_reflex_and_recovery_works() {
    let faults = Faults {
        command_bursts: vec![Burst { at: 100, len: 20 }],
        ..Faults::default()
    };
    let m = mock(MockMode::Lockstep, faults, 6);
    let mut robot = connect(&m);
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    motion.set_target(Twist::linear(0.05, 0.0, 0.0)).unwrap();
    run_for(&mut robot, motion.as_ref(), 300);
    let e = finish(motion).unwrap_err();
    assert_eq!(
        e,
        RobotError::Reflex {
            reasons: vec!["communication_constraints_violation".into()]
        }
    );
    assert_eq!(robot.read_state().unwrap().mode, farl_core::ArmMode::Reflex);
    // A new motion is refused until recovery.
    assert!(matches!(
        robot.start_cartesian_velocity(&CartesianVelocityConfig::default()),
        Err(RobotError::Rejected(_))
    ));
    robot.recover().expect("automatic error recovery");
    assert_eq!(robot.read_state().unwrap().mode, farl_core::ArmMode::Idle);
    // The burst is at motion tick 100 of every motion: this one ends before it.
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    finish(motion).expect("second motion after recovery");
    assert_eq!(m.stats().recoveries, 1);
}

#[test]
fn a_stopped_stream_times_out_in_about_one_second() {
    let faults = Faults {
        stop_stream_at: Some(50),
        ..Faults::default()
    };
    let m = mock(MockMode::Lockstep, faults, 7);
    let mut robot = connect(&m);
    let t0 = Instant::now();
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    let e = motion.join().unwrap_err();
    let took = t0.elapsed();
    assert!(
        matches!(&e, RobotError::Network(msg) if msg.contains("1000 ms")),
        "{e}"
    );
    // The lockstep ticks before the stream stops take milliseconds: the motion ends about
    // 1000 ms after the last state (1.01-1.03 s measured), not seconds later.
    assert!(
        took >= Duration::from_millis(950) && took < Duration::from_millis(1500),
        "{took:?}"
    );
    // The client gave up on the motion, so it told the robot to stop.
    assert_eq!(m.stats().stop_moves, 1);
}

#[test]
fn tcp_loss_mid_motion_is_a_network_error() {
    let faults = Faults {
        tcp_close_at: Some(100),
        ..Faults::default()
    };
    let m = mock(MockMode::Lockstep, faults, 8);
    let mut robot = connect(&m);
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    let e = motion.join().unwrap_err();
    assert!(
        matches!(&e, RobotError::Network(msg) if msg.contains("TCP")),
        "{e}"
    );
}

#[test]
fn a_version_mismatch_is_refused() {
    let faults = Faults {
        version: 4,
        ..Faults::default()
    };
    let m = mock(MockMode::Lockstep, faults, 9);
    let mut robot = Franka::new(FrankaConfig {
        addr: m.addr().to_string(),
        ..FrankaConfig::default()
    });
    assert_eq!(
        robot.connect().unwrap_err(),
        RobotError::IncompatibleVersion {
            server: 4,
            client: 5
        }
    );
}

#[test]
fn packets_from_a_second_socket_are_ignored() {
    let m = mock(MockMode::Lockstep, Faults::default(), 10);
    let mut robot = connect(&m);
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    let intruder = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut buf = [0u8; ROBOT_COMMAND_SIZE];
    for _ in 0..50 {
        // A well-formed command with the current id and a violent twist: accepted, it would
        // trip the velocity reflex.
        let id = (robot.read_state().unwrap().time * 1e3).round() as u64;
        let cmd = RobotCommand {
            message_id: id,
            o_dp_ee_c: [1.5, 0.0, 0.0, 0.0, 0.0, 0.0],
            ..RobotCommand::default()
        };
        cmd.encode(&mut buf);
        intruder.send_to(&buf, m.udp_addr()).unwrap();
        std::thread::sleep(Duration::from_micros(500));
    }
    run_for(&mut robot, motion.as_ref(), 50);
    finish(motion).expect("intruder had no effect");
    let s = m.stats();
    assert_eq!(s.foreign_packets, 50, "{s:?}");
    assert!(s.reflexes.is_empty());
    assert!(s.peaks.velocity[0] < 0.01, "{s:?}");
}

#[test]
fn forced_reflex_user_stop_rejection_and_malformed_state_are_typed() {
    let cfg = CartesianVelocityConfig::default();
    let m = mock(
        MockMode::Lockstep,
        Faults {
            reflex_at: Some(30),
            ..Faults::default()
        },
        11,
    );
    let mut robot = connect(&m);
    let e = robot
        .start_cartesian_velocity(&cfg)
        .unwrap()
        .join()
        .unwrap_err();
    assert_eq!(
        e,
        RobotError::Reflex {
            reasons: vec!["cartesian_reflex".into()]
        }
    );

    let m = mock(
        MockMode::Lockstep,
        Faults {
            user_stop_at: Some(30),
            ..Faults::default()
        },
        12,
    );
    let mut robot = connect(&m);
    assert_eq!(
        robot
            .start_cartesian_velocity(&cfg)
            .unwrap()
            .join()
            .unwrap_err(),
        RobotError::UserStop
    );

    let m = mock(
        MockMode::Lockstep,
        Faults {
            reject_move: Some(MoveStatus::CommandNotPossibleRejected),
            ..Faults::default()
        },
        13,
    );
    let mut robot = connect(&m);
    match robot.start_cartesian_velocity(&cfg) {
        Err(RobotError::Rejected(msg)) => {
            assert!(msg.contains("CommandNotPossibleRejected"), "{msg}")
        }
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("Move was accepted"),
    }

    for len in [100usize, 2400] {
        let m = mock(
            MockMode::Lockstep,
            Faults {
                malformed_state_at: Some((30, len)),
                ..Faults::default()
            },
            14,
        );
        let mut robot = connect(&m);
        let e = robot
            .start_cartesian_velocity(&cfg)
            .unwrap()
            .join()
            .unwrap_err();
        assert!(
            matches!(&e, RobotError::Protocol(msg) if msg.contains(&format!("{len} bytes"))),
            "{e}"
        );
    }
}

#[test]
fn free_running_mode_streams_at_one_kilohertz() {
    let m = mock(MockMode::FreeRunning, Faults::default(), 15);
    let mut robot = connect(&m);
    let t0 = robot.read_state().unwrap().time;
    let wall = Instant::now();
    std::thread::sleep(Duration::from_millis(300));
    let dt_robot = robot.read_state().unwrap().time - t0;
    let dt_wall = wall.elapsed().as_secs_f64();
    // The robot clock follows the wall clock (generous margins: a loaded machine lags).
    assert!(
        dt_robot > 0.2 * dt_wall && dt_robot < 1.2 * dt_wall + 0.01,
        "{dt_robot} vs {dt_wall}"
    );
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    motion.set_target(Twist::linear(0.02, 0.0, 0.0)).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let result = finish(motion);
    let s = m.stats();
    assert!(s.commands_applied >= 50, "{s:?}");
    // Only a communication reflex (a stalled machine) is an acceptable end besides success.
    if let Err(e) = result {
        assert_eq!(
            e,
            RobotError::Reflex {
                reasons: vec!["communication_constraints_violation".into()]
            }
        );
    }
}

#[test]
fn an_invalid_realtime_priority_is_refused_at_connect() {
    let m = mock(MockMode::Lockstep, Faults::default(), 17);
    let mut robot = Franka::new(FrankaConfig {
        addr: m.addr().to_string(),
        realtime_priority: Some(0),
        ..FrankaConfig::default()
    });
    match robot.connect() {
        Err(RobotError::InvalidCommand(msg)) => assert!(msg.contains("1..=99"), "{msg}"),
        other => panic!("{other:?}"),
    }
    // A valid priority either is granted (the loop then runs SCHED_FIFO) or is refused with a
    // message that says what to do; which one depends on the machine's permissions.
    let mut robot = Franka::new(FrankaConfig {
        addr: m.addr().to_string(),
        realtime_priority: Some(10),
        ..FrankaConfig::default()
    });
    match robot.connect() {
        Ok(()) => {
            let motion = robot
                .start_cartesian_velocity(&CartesianVelocityConfig::default())
                .unwrap();
            run_for(&mut robot, motion.as_ref(), 50);
            finish(motion).unwrap();
        }
        Err(RobotError::InvalidCommand(msg)) => assert!(msg.contains("CAP_SYS_NICE"), "{msg}"),
        Err(e) => panic!("{e}"),
    }
}

#[test]
fn a_stalled_client_is_timed_out_and_the_next_one_served() {
    let m = MockFranka::start(MockConfig {
        handshake_timeout: Duration::from_millis(300),
        ..MockConfig::default()
    })
    .expect("mock starts");
    // A half-open connection: connected, never sends its Connect request.
    let stalled = std::net::TcpStream::connect(m.addr()).unwrap();
    std::thread::sleep(Duration::from_millis(50));
    let t0 = Instant::now();
    let mut robot = connect(&m);
    let waited = t0.elapsed();
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    run_for(&mut robot, motion.as_ref(), 20);
    finish(motion).unwrap();
    let s = m.stats();
    assert_eq!((s.sessions, s.timed_out_sessions), (2, 1), "{s:?}");
    assert!(waited < Duration::from_secs(5), "served after {waited:?}");
    drop(stalled);
}

#[test]
fn a_malformed_state_longer_than_a_datagram_is_refused_at_start() {
    let faults = Faults {
        malformed_state_at: Some((3, usize::MAX)),
        ..Faults::default()
    };
    let err = MockFranka::start(MockConfig {
        faults,
        ..MockConfig::default()
    })
    .err()
    .expect("refused");
    assert!(err.to_string().contains("malformed_state_at"), "{err}");
    // Bursts that reach past the last tick do not overflow.
    let faults = Faults {
        state_bursts: vec![Burst {
            at: u64::MAX,
            len: u64::MAX,
        }],
        ..Faults::default()
    };
    let m = mock(MockMode::Lockstep, faults, 0);
    let mut robot = connect(&m);
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    run_for(&mut robot, motion.as_ref(), 20);
    finish(motion).unwrap();
}

#[test]
fn the_state_reports_the_controller_the_move_asked_for() {
    use farl_hw::franka::protocol::{ControllerMode, ControllerModeState};
    for (asked, reported) in [
        (
            ControllerMode::JointImpedance,
            ControllerModeState::JointImpedance,
        ),
        (
            ControllerMode::CartesianImpedance,
            ControllerModeState::CartesianImpedance,
        ),
    ] {
        let m = mock(MockMode::Lockstep, Faults::default(), 12);
        let mut robot = Franka::new(FrankaConfig {
            addr: m.addr().to_string(),
            controller_mode: asked,
            ..FrankaConfig::default()
        });
        robot.connect().unwrap();
        let motion = robot
            .start_cartesian_velocity(&CartesianVelocityConfig::default())
            .unwrap();
        run_for(&mut robot, motion.as_ref(), 50);
        let during = robot.read_robot_state().unwrap().controller_mode;
        finish(motion).unwrap();
        assert_eq!(during, reported, "asked for {asked:?}");
        // A motion the client finishes itself needs no StopMove.
        assert_eq!(m.stats().stop_moves, 0);
    }
}

#[test]
fn a_controller_mismatch_ends_the_motion_with_a_stop_move() {
    use farl_hw::franka::protocol::ControllerModeState;
    let faults = Faults {
        report_controller: Some(ControllerModeState::CartesianImpedance),
        ..Faults::default()
    };
    let m = mock(MockMode::Lockstep, faults, 13);
    let mut robot = connect(&m);
    let motion = robot
        .start_cartesian_velocity(&CartesianVelocityConfig::default())
        .unwrap();
    let e = motion.join().unwrap_err();
    assert!(
        matches!(&e, RobotError::Protocol(msg) if msg.contains("asked for JointImpedance")),
        "{e}"
    );
    let s = m.stats();
    assert_eq!(s.stop_moves, 1, "the adapter tells the robot to stop");
    assert_eq!(s.last_move_status, Some(MoveStatus::Preempted));
}
