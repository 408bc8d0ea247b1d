//! The `franka` robot: a [`Robot`] over the FCI-style protocol.
//!
//! `connect` performs the handshake (TCP connect → bind UDP → Connect{5, udp_port} → first state
//! fixes the robot's UDP address). `start_cartesian_velocity` sends Move and hands the sockets to a
//! real-time thread that, every cycle: blocks for a newer state, drains the socket keeping the
//! highest `message_id`, checks the robot mode and the TCP channel, runs the [`TwistShaper`], and
//! sends one command echoing that id. It never allocates in steady state (errors, which end the
//! loop, are the only allocations). Stopping ramps the twist to zero and then resends the last
//! command with `motion_generation_finished` until the robot reports Idle and Move answers Success.

use std::io::Write;
use std::net::{SocketAddr, TcpStream, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use farl_core::{
    ArmState, CartesianVelocityConfig, MotionHandle, Robot, RobotError, RobotLimits, Twist,
};
use nalgebra::{Vector3, Vector6};
use serde::Deserialize;

use super::protocol::service::{FrameReader, Poll};
use super::protocol::{
    CollisionBehavior, ControllerMode, ControllerModeState, MotionGeneratorMode, MoveDeviation,
    MoveRequest, MoveStatus, Request, Response, RobotCommand, RobotMode, RobotState, SetterStatus,
    PROTOCOL_VERSION, ROBOT_COMMAND_SIZE, ROBOT_STATE_SIZE,
};
use crate::kinematics;
use crate::safety::{twist_to_vec, vec_to_twist, ShaperInput, TargetSlot, TwistShaper};

/// Typed config of the `franka` robot (TOML section of `robot = "franka"`).
#[derive(Clone, Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FrankaConfig {
    /// Controller address, `host:port` (default `127.0.0.1:1337`; FCI uses port 1337).
    pub addr: String,
    /// No newer state for this long ends a motion with a network error, ms (default 1000, as
    /// FCI).
    pub udp_timeout_ms: u64,
    /// Timeout of TCP connect and of each service response, ms (default 5000).
    pub service_timeout_ms: u64,
    /// Joint stiffness sent at connect (N·m/rad), if set (default: none sent).
    pub joint_impedance: Option<[f64; 7]>,
    /// Cartesian stiffness sent at connect, if set (default: none sent).
    pub cartesian_impedance: Option<[f64; 6]>,
    /// Uniform contact/collision torque (N·m) and force (N) thresholds sent at connect, if set
    /// (default: none sent).
    pub collision_thresholds: Option<(f64, f64)>,
    /// SCHED_FIFO priority (1..=99) of the real-time thread (default `None`: the OS default). On
    /// a real arm set it (with CAP_SYS_NICE or an rtprio limit): `connect` checks it can be
    /// granted.
    pub realtime_priority: Option<i32>,
    /// The controller a motion runs under: `"JointImpedance"` (default, libfranka's default for
    /// Cartesian velocity control) or `"CartesianImpedance"`. A robot that reports another one
    /// during the motion ends it with an error, as libfranka does.
    pub controller_mode: ControllerMode,
}

impl Default for FrankaConfig {
    fn default() -> Self {
        Self {
            addr: "127.0.0.1:1337".into(),
            udp_timeout_ms: 1000,
            service_timeout_ms: 5000,
            joint_impedance: None,
            cartesian_impedance: None,
            collision_thresholds: None,
            realtime_priority: None,
            controller_mode: ControllerMode::JointImpedance,
        }
    }
}

/// Gives the calling thread SCHED_FIFO `priority`.
fn set_realtime_priority(priority: i32) -> Result<(), RobotError> {
    if !(1..=99).contains(&priority) {
        return Err(RobotError::InvalidCommand(format!(
            "realtime_priority must be in 1..=99, got {priority}"
        )));
    }
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pthread_self() is the calling thread and `param` outlives the call.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if rc != 0 {
        return Err(RobotError::InvalidCommand(format!(
            "cannot give the real-time thread SCHED_FIFO priority {priority}: {} \
             (needs CAP_SYS_NICE or an rtprio limit; or unset realtime_priority)",
            std::io::Error::from_raw_os_error(rc)
        )));
    }
    Ok(())
}

fn tcp_lost() -> RobotError {
    RobotError::Network("robot closed the TCP connection mid-motion".into())
}

fn net(what: &str, e: std::io::Error) -> RobotError {
    RobotError::Network(format!("{what}: {e}"))
}

/// The sockets and protocol state of one connection; owned by the real-time thread during a
/// motion and by the [`Franka`] otherwise.
struct Connection {
    tcp: TcpStream,
    reader: FrameReader,
    udp: UdpSocket,
    robot_udp: SocketAddr,
    next_id: u32,
    last: Box<RobotState>,
    udp_timeout: Duration,
    service_timeout: Duration,
    buf: Box<[u8; 4096]>,
}

impl Connection {
    fn request(&mut self, req: Request) -> Result<(u32, Response), RobotError> {
        let id = self.next_id;
        self.next_id = self.next_id.wrapping_add(1);
        self.tcp
            .write_all(&req.encode(id))
            .map_err(|e| net("sending a service request", e))?;
        let resp = self.read_response(id)?;
        Ok((id, resp))
    }

    /// Blocks (up to the service timeout) for the response to request `id`.
    fn read_response(&mut self, id: u32) -> Result<Response, RobotError> {
        self.tcp
            .set_nonblocking(false)
            .and_then(|_| self.tcp.set_read_timeout(Some(self.service_timeout)))
            .map_err(|e| net("configuring the TCP socket", e))?;
        let deadline = Instant::now() + self.service_timeout;
        loop {
            if Instant::now() > deadline {
                return Err(RobotError::Network("no service response in time".into()));
            }
            match self.reader.poll(&mut self.tcp) {
                Ok(Poll::Frame(n)) => {
                    let decoded = Response::decode(self.reader.frame(n));
                    self.reader.consume(n);
                    let (h, r) = decoded?;
                    if h.command_id == id {
                        return Ok(r);
                    }
                    // A late answer to an earlier request: not ours, skip it.
                }
                Ok(Poll::Pending) => {}
                Ok(Poll::Closed) => {
                    return Err(RobotError::Network(
                        "robot closed the TCP connection".into(),
                    ))
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                    return Err(RobotError::Network("no service response in time".into()))
                }
                Err(e) => return Err(net("reading a service response", e)),
            }
        }
    }

    fn setter(&mut self, req: Request) -> Result<(), RobotError> {
        let command = req.command();
        match self.request(req)? {
            (_, Response::Status(_, SetterStatus::Success)) => Ok(()),
            (_, Response::Status(c, s)) => {
                Err(RobotError::Rejected(format!("{}: {}", c.name(), s.name())))
            }
            (_, other) => Err(RobotError::Protocol(format!(
                "unexpected response {other:?} to {command:?}"
            ))),
        }
    }

    /// Waits for a state newer than `after` from the robot, then drains the socket keeping the
    /// newest. Wrong-size datagrams from the robot are protocol errors; datagrams from other
    /// addresses are ignored. Does not allocate.
    fn recv_newer(
        &mut self,
        after: u64,
        out: &mut RobotState,
        watch_tcp: bool,
    ) -> Result<(), RobotError> {
        let start = Instant::now();
        let mut got = false;
        while !got {
            match self.udp.recv_from(&mut self.buf[..]) {
                Ok((n, from)) => {
                    if from != self.robot_udp {
                        continue;
                    }
                    got = self.take_if_newer(n, after, out)?;
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    // No state for a while: during a motion, find out whether the robot hung up.
                    if watch_tcp && matches!(self.reader.poll(&mut self.tcp), Ok(Poll::Closed)) {
                        return Err(tcp_lost());
                    }
                }
                Err(e) => return Err(net("receiving robot state", e)),
            }
            if !got && start.elapsed() >= self.udp_timeout {
                return Err(RobotError::Network(format!(
                    "no new robot state for {} ms",
                    self.udp_timeout.as_millis()
                )));
            }
        }
        self.udp
            .set_nonblocking(true)
            .map_err(|e| net("configuring the UDP socket", e))?;
        let drained = loop {
            match self.udp.recv_from(&mut self.buf[..]) {
                Ok((n, from)) if from == self.robot_udp => {
                    let newest = out.message_id;
                    if let Err(e) = self.take_if_newer(n, newest, out) {
                        break Err(e);
                    }
                }
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break Ok(()),
                Err(e) => break Err(net("draining robot states", e)),
            }
        };
        self.udp
            .set_nonblocking(false)
            .map_err(|e| net("configuring the UDP socket", e))?;
        drained
    }

    fn take_if_newer(
        &self,
        n: usize,
        after: u64,
        out: &mut RobotState,
    ) -> Result<bool, RobotError> {
        if n != ROBOT_STATE_SIZE {
            return Err(RobotError::Protocol(format!(
                "robot state datagram of {n} bytes (expected {ROBOT_STATE_SIZE})"
            )));
        }
        let id = u64::from_le_bytes(self.buf[0..8].try_into().expect("8 bytes"));
        if id <= after {
            return Ok(false); // duplicate or reordered: older than what we have
        }
        *out = RobotState::decode(&self.buf[..n])?;
        Ok(true)
    }

    /// The newest state: drains what is queued, then waits for one more so that a receive
    /// buffer that filled while idle cannot hand back a stale state.
    fn fresh_state(&mut self) -> Result<RobotState, RobotError> {
        let mut s = *self.last;
        let after = s.message_id;
        self.recv_newer(after, &mut s, false)?;
        let after = s.message_id;
        self.recv_newer(after, &mut s, false)?;
        *self.last = s;
        Ok(s)
    }
}

/// Cycle timing of a motion's real-time loop, for benchmarks.
#[derive(Clone, Debug, Default)]
pub struct LoopTiming {
    /// Compute time per cycle (state received → command sent), ns.
    pub compute_ns: Vec<u32>,
    /// Time between consecutive cycle starts, ns (its spread is the loop's jitter).
    pub period_ns: Vec<u32>,
}

/// Cycles of timing kept per motion (10 minutes at 1 kHz); later cycles are not recorded, so
/// recording never reallocates.
const TIMING_CAPACITY: usize = 600_000;

struct MotionShared {
    target: TargetSlot,
    stop: AtomicBool,
    running: AtomicBool,
    error: Mutex<Option<RobotError>>,
    latest: Mutex<RobotState>,
    timing: Mutex<LoopTiming>,
}

/// A running Cartesian-velocity motion of a [`Franka`].
pub struct FrankaMotion {
    shared: Arc<MotionShared>,
    thread: Option<JoinHandle<Result<(), RobotError>>>,
}

impl FrankaMotion {
    /// Cycle timing recorded so far (complete after `join`).
    pub fn timing(&self) -> LoopTiming {
        self.shared
            .timing
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Whether the real-time loop is still running.
    pub fn is_running(&self) -> bool {
        self.shared.running.load(Ordering::SeqCst)
    }

    /// Waits for the loop to end and reports how it ended, keeping the handle (for timing).
    pub fn wait(&mut self) -> Result<(), RobotError> {
        match self.thread.take() {
            Some(t) => t
                .join()
                .unwrap_or_else(|_| Err(RobotError::Protocol("real-time thread panicked".into()))),
            None => Ok(()),
        }
    }
}

impl MotionHandle for FrankaMotion {
    fn set_target(&self, twist: Twist) -> Result<(), RobotError> {
        if let Some(e) = self.poll_error() {
            return Err(e);
        }
        self.shared.target.set(twist)
    }
    fn stop(&mut self) -> Result<(), RobotError> {
        self.shared.stop.store(true, Ordering::SeqCst);
        Ok(())
    }
    fn join(mut self: Box<Self>) -> Result<(), RobotError> {
        self.wait()
    }
    fn poll_error(&self) -> Option<RobotError> {
        self.shared
            .error
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }
}

impl Drop for FrankaMotion {
    fn drop(&mut self) {
        // A motion nobody owns any more must not keep the arm moving.
        self.shared.stop.store(true, Ordering::SeqCst);
        let _ = self.wait();
    }
}

/// The `franka` robot adapter.
pub struct Franka {
    cfg: FrankaConfig,
    limits: RobotLimits,
    conn: Arc<Mutex<Option<Connection>>>,
    active: Option<Arc<MotionShared>>,
}

impl Franka {
    /// An unconnected adapter.
    pub fn new(cfg: FrankaConfig) -> Self {
        Self {
            cfg,
            limits: kinematics::panda_limits(),
            conn: Arc::new(Mutex::new(None)),
            active: None,
        }
    }

    fn motion_running(&self) -> bool {
        self.active
            .as_ref()
            .is_some_and(|m| m.running.load(Ordering::SeqCst))
    }

    fn with_conn<T>(
        &mut self,
        f: impl FnOnce(&mut Connection) -> Result<T, RobotError>,
    ) -> Result<T, RobotError> {
        if self.motion_running() {
            return Err(RobotError::InvalidCommand(
                "a motion is running; stop it first".into(),
            ));
        }
        let mut g = self.conn.lock().unwrap_or_else(|p| p.into_inner());
        let conn = g
            .as_mut()
            .ok_or_else(|| RobotError::Network("not connected; call connect() first".into()))?;
        f(conn)
    }

    /// The newest raw protocol state.
    pub fn read_robot_state(&mut self) -> Result<RobotState, RobotError> {
        if self.motion_running() {
            let m = self.active.as_ref().expect("running implies active");
            return Ok(*m.latest.lock().unwrap_or_else(|p| p.into_inner()));
        }
        self.with_conn(|c| c.fresh_state())
    }

    /// Starts a Cartesian-velocity motion; the concrete handle also exposes loop timing.
    pub fn start_motion(
        &mut self,
        config: &CartesianVelocityConfig,
    ) -> Result<FrankaMotion, RobotError> {
        let shaper = TwistShaper::new(config, &self.limits)?;
        if self.motion_running() {
            return Err(RobotError::InvalidCommand(
                "a motion is already running".into(),
            ));
        }
        let mut conn = self
            .conn
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take()
            .ok_or_else(|| RobotError::Network("not connected; call connect() first".into()))?;
        let started = (|| {
            let s = conn.fresh_state()?;
            if s.robot_mode != RobotMode::Idle {
                return Err(RobotError::Rejected(format!(
                    "robot is in mode {} (errors: {}); call recover() first",
                    s.robot_mode.name(),
                    s.error_names().join(", ")
                )));
            }
            let dev = MoveDeviation {
                translation: 10.0,
                rotation: 3.12,
                elbow: 2.0 * std::f64::consts::PI,
            };
            let (id, resp) = conn.request(Request::Move(MoveRequest {
                controller_mode: self.cfg.controller_mode,
                motion_generator_mode: MotionGeneratorMode::CartesianVelocity,
                max_path_deviation: dev,
                max_goal_pose_deviation: dev,
            }))?;
            match resp {
                Response::Move(MoveStatus::MotionStarted) => Ok(id),
                Response::Move(s) => Err(RobotError::Rejected(format!("Move: {}", s.name()))),
                other => Err(RobotError::Protocol(format!(
                    "unexpected response {other:?} to Move"
                ))),
            }
        })();
        let move_id = match started {
            Ok(id) => id,
            Err(e) => {
                *self.conn.lock().unwrap_or_else(|p| p.into_inner()) = Some(conn);
                return Err(e);
            }
        };
        let shared = Arc::new(MotionShared {
            target: TargetSlot::default(),
            stop: AtomicBool::new(false),
            running: AtomicBool::new(true),
            error: Mutex::new(None),
            latest: Mutex::new(*conn.last),
            timing: Mutex::new(LoopTiming::default()),
        });
        let sh = shared.clone();
        let home = self.conn.clone();
        let priority = self.cfg.realtime_priority;
        let controller = self.cfg.controller_mode;
        let thread = std::thread::Builder::new()
            .name("franka-rt".into())
            .spawn(move || {
                if let Some(p) = priority {
                    // Checked at connect, so this succeeds; if it does not, run unprioritised
                    // rather than abandon a motion the robot has already started.
                    let _ = set_realtime_priority(p);
                }
                let mut timing = LoopTiming {
                    compute_ns: Vec::with_capacity(TIMING_CAPACITY),
                    period_ns: Vec::with_capacity(TIMING_CAPACITY),
                };
                let result =
                    realtime_loop(&mut conn, move_id, controller, &shaper, &sh, &mut timing);
                // Leave the sockets in blocking mode for the service calls that follow.
                let _ = conn.tcp.set_nonblocking(false);
                let _ = conn.udp.set_nonblocking(false);
                *sh.timing.lock().unwrap_or_else(|p| p.into_inner()) = timing;
                if let Err(e) = &result {
                    *sh.error.lock().unwrap_or_else(|p| p.into_inner()) = Some(e.clone());
                }
                *home.lock().unwrap_or_else(|p| p.into_inner()) = Some(conn);
                sh.running.store(false, Ordering::SeqCst);
                result
            })
            .map_err(|e| net("spawning the real-time thread", e))?;
        self.active = Some(shared.clone());
        Ok(FrankaMotion {
            shared,
            thread: Some(thread),
        })
    }
}

/// Reads the final Move response and turns it into how the motion ended.
fn motion_end(
    conn: &mut Connection,
    move_id: u32,
    state: &RobotState,
    finishing: bool,
) -> Result<(), RobotError> {
    if state.robot_mode == RobotMode::UserStopped {
        // Consume the response so the channel stays in sync; the mode says it all.
        let _ = conn.read_response(move_id);
        return Err(RobotError::UserStop);
    }
    let status = match conn.read_response(move_id)? {
        Response::Move(s) => s,
        other => {
            return Err(RobotError::Protocol(format!(
                "unexpected response {other:?} to Move"
            )))
        }
    };
    end_from_status(status, state, finishing)
}

fn end_from_status(
    status: MoveStatus,
    state: &RobotState,
    finishing: bool,
) -> Result<(), RobotError> {
    match status {
        MoveStatus::Success if finishing => Ok(()),
        MoveStatus::Success => Err(RobotError::Protocol(
            "robot finished the motion although the client did not".into(),
        )),
        MoveStatus::ReflexAborted => {
            let mut reasons = state.reflex_names();
            if reasons.is_empty() {
                reasons = state.error_names();
            }
            Err(RobotError::Reflex { reasons })
        }
        MoveStatus::EmergencyAborted => Err(RobotError::UserStop),
        MoveStatus::InputErrorAborted => Err(RobotError::InvalidCommand(
            "robot refused a commanded value (InputErrorAborted)".into(),
        )),
        other => Err(RobotError::Rejected(format!("Move: {}", other.name()))),
    }
}

/// Runs a motion to its end. Where the client ends it (a fault of its own: a lost state stream,
/// a refused target, a controller mismatch) while the robot still moves, it asks the robot to
/// stop with `StopMove`, as libfranka does, so the arm is never left in a motion nobody drives.
fn realtime_loop(
    conn: &mut Connection,
    move_id: u32,
    controller: ControllerMode,
    shaper: &TwistShaper,
    shared: &MotionShared,
    timing: &mut LoopTiming,
) -> Result<(), RobotError> {
    let mut robot_ended = false;
    let result = drive_motion(
        conn,
        move_id,
        controller,
        shaper,
        shared,
        timing,
        &mut robot_ended,
    );
    if result.is_err() && !robot_ended {
        // Best effort: over a closed connection there is nobody to tell.
        let _ = conn
            .tcp
            .set_nonblocking(false)
            .map_err(|e| net("configuring the TCP socket", e))
            .and_then(|_| conn.request(Request::StopMove));
    }
    result
}

/// Looks at the TCP channel once per cycle: its closure ends the motion; an early final status
/// of the Move is left for `motion_end` to read; any other frame is a stray one and dropped.
fn poll_service_channel(conn: &mut Connection, move_id: u32) -> Result<(), RobotError> {
    match conn.reader.poll(&mut conn.tcp) {
        Ok(Poll::Closed) => Err(tcp_lost()),
        Ok(Poll::Pending) => Ok(()),
        Ok(Poll::Frame(n)) => match Response::decode(conn.reader.frame(n)) {
            Ok((h, Response::Move(s)))
                if h.command_id == move_id && s != MoveStatus::MotionStarted =>
            {
                Ok(())
            }
            Ok(_) => {
                conn.reader.consume(n);
                Ok(())
            }
            Err(e) => Err(e.into()),
        },
        Err(e) => Err(net("polling the TCP connection", e)),
    }
}

/// The real-time loop of [`realtime_loop`]; sets `robot_ended` when the robot ended the motion.
fn drive_motion(
    conn: &mut Connection,
    move_id: u32,
    controller: ControllerMode,
    shaper: &TwistShaper,
    shared: &MotionShared,
    timing: &mut LoopTiming,
    robot_ended: &mut bool,
) -> Result<(), RobotError> {
    let expected = ControllerModeState::from(controller);
    conn.udp
        .set_read_timeout(Some(conn.udp_timeout.min(Duration::from_millis(10))))
        .map_err(|e| net("configuring the UDP socket", e))?;
    conn.tcp
        .set_nonblocking(true)
        .map_err(|e| net("configuring the TCP socket", e))?;
    let mut state = *conn.last;
    let mut cmd = RobotCommand::default();
    let mut out = [0u8; ROBOT_COMMAND_SIZE];
    let mut started = false;
    let mut finishing = false;
    let mut seen_seq = 0u64;
    let mut target = Vector6::zeros();
    let mut target_time = 0.0f64;
    let mut last_start: Option<Instant> = None;
    let mut tool = kinematics::hand_transform();
    loop {
        let after = state.message_id;
        conn.recv_newer(after, &mut state, true)?;
        let t0 = Instant::now();
        if let Some(prev) = last_start {
            if timing.period_ns.len() < timing.period_ns.capacity() {
                timing
                    .period_ns
                    .push((t0 - prev).as_nanos().min(u32::MAX as u128) as u32);
            }
        }
        last_start = Some(t0);
        if let Ok(mut g) = shared.latest.try_lock() {
            *g = state;
        }
        poll_service_channel(conn, move_id)?;
        let now = state.message_id as f64 * 1e-3;
        if state.robot_mode != RobotMode::Move {
            if !started && state.robot_mode == RobotMode::Idle {
                // States sent before the robot switched to Move: nothing to answer.
                continue;
            }
            *robot_ended = true;
            return motion_end(conn, move_id, &state, finishing);
        }
        if state.controller_mode != expected {
            return Err(RobotError::Protocol(format!(
                "robot runs the motion under {:?}, the Move asked for {controller:?}",
                state.controller_mode
            )));
        }
        if !started {
            started = true;
            target_time = now;
            // The end-effector frame the robot reports, for the joint-velocity envelope.
            tool = kinematics::from_column_major(&state.f_t_ee);
        }
        if let Some((tw, seq)) = shared.target.try_get() {
            if seq != seen_seq {
                seen_seq = seq;
                target_time = now;
            }
            target = twist_to_vec(&tw);
        }
        let stopping = shared.stop.load(Ordering::Relaxed);
        let last_v = Vector6::from_column_slice(&state.o_dp_ee_c);
        let last_a = Vector6::from_column_slice(&state.o_ddp_ee_c);
        let scale = kinematics::joint_velocity_scale(
            &state.q,
            &tool,
            &target,
            &kinematics::DQ_MAX,
            crate::sim_panda::JOINT_VELOCITY_FRACTION,
        );
        let v = shaper.step(&ShaperInput {
            target: target * scale,
            target_age: now - target_time,
            stopping,
            ee_position: Vector3::new(state.o_t_ee[12], state.o_t_ee[13], state.o_t_ee[14]),
            last_velocity: last_v,
            last_acceleration: last_a,
        })?;
        if stopping && v.norm() < 1e-5 && last_a.norm() < 1e-2 {
            finishing = true;
        }
        cmd.message_id = state.message_id;
        cmd.o_dp_ee_c.copy_from_slice(v.as_slice());
        cmd.motion_generation_finished = finishing;
        cmd.encode(&mut out);
        conn.udp
            .send_to(&out, conn.robot_udp)
            .map_err(|e| net("sending a command", e))?;
        if timing.compute_ns.len() < timing.compute_ns.capacity() {
            timing
                .compute_ns
                .push(t0.elapsed().as_nanos().min(u32::MAX as u128) as u32);
        }
    }
}

fn to_arm_state(s: &RobotState) -> ArmState {
    ArmState {
        ee_pose: kinematics::from_column_major(&s.o_t_ee),
        ee_twist: vec_to_twist(&Vector6::from_column_slice(&s.o_dp_ee_c)),
        q: s.q.to_vec(),
        dq: s.dq.to_vec(),
        mode: s.robot_mode.into(),
        errors: s.error_names(),
        time: s.message_id as f64 * 1e-3,
    }
}

impl Robot for Franka {
    fn connect(&mut self) -> Result<(), RobotError> {
        if self.motion_running() {
            return Err(RobotError::InvalidCommand("a motion is running".into()));
        }
        if let Some(p) = self.cfg.realtime_priority {
            // Probe on a throwaway thread so a refusal surfaces now, not mid-motion.
            std::thread::spawn(move || set_realtime_priority(p))
                .join()
                .map_err(|_| RobotError::Protocol("priority probe panicked".into()))??;
        }
        let service_timeout = Duration::from_millis(self.cfg.service_timeout_ms.max(1));
        let addr: SocketAddr = self
            .cfg
            .addr
            .to_socket_addrs()
            .map_err(|e| net(&format!("resolving `{}`", self.cfg.addr), e))?
            .next()
            .ok_or_else(|| {
                RobotError::Network(format!("`{}` resolves to nothing", self.cfg.addr))
            })?;
        let tcp = TcpStream::connect_timeout(&addr, service_timeout)
            .map_err(|e| net(&format!("connecting to {addr}"), e))?;
        tcp.set_nodelay(true).map_err(|e| net("TCP_NODELAY", e))?;
        let local_ip = tcp.local_addr().map_err(|e| net("local address", e))?.ip();
        let udp =
            UdpSocket::bind(SocketAddr::new(local_ip, 0)).map_err(|e| net("binding UDP", e))?;
        let udp_port = udp.local_addr().map_err(|e| net("UDP address", e))?.port();
        let udp_timeout = Duration::from_millis(self.cfg.udp_timeout_ms.max(1));
        udp.set_read_timeout(Some(udp_timeout))
            .map_err(|e| net("UDP timeout", e))?;
        let mut conn = Connection {
            tcp,
            reader: FrameReader::default(),
            udp,
            // Fixed by the first state below; until then only the robot's IP is known.
            robot_udp: SocketAddr::new(addr.ip(), 0),
            next_id: 1,
            last: Box::default(),
            udp_timeout,
            service_timeout,
            buf: Box::new([0u8; 4096]),
        };
        let (_, resp) = conn.request(Request::Connect {
            version: PROTOCOL_VERSION,
            udp_port,
        })?;
        resp.check_connect()?;
        // The first state from the robot's IP tells us where commands go.
        let start = Instant::now();
        loop {
            match conn.udp.recv_from(&mut conn.buf[..]) {
                Ok((n, from)) if from.ip() == addr.ip() => {
                    conn.robot_udp = from;
                    let mut s = RobotState::default();
                    conn.take_if_newer(n, 0, &mut s)?;
                    *conn.last = s;
                    break;
                }
                Ok(_) => {}
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(e) => return Err(net("waiting for the first robot state", e)),
            }
            if start.elapsed() > udp_timeout {
                return Err(RobotError::Network("no robot state after Connect".into()));
            }
        }
        if let Some((torque, force)) = self.cfg.collision_thresholds {
            conn.setter(Request::SetCollisionBehavior(Box::new(CollisionBehavior {
                lower_torque_thresholds_acceleration: [torque; 7],
                upper_torque_thresholds_acceleration: [torque; 7],
                lower_torque_thresholds_nominal: [torque; 7],
                upper_torque_thresholds_nominal: [torque; 7],
                lower_force_thresholds_acceleration: [force; 6],
                upper_force_thresholds_acceleration: [force; 6],
                lower_force_thresholds_nominal: [force; 6],
                upper_force_thresholds_nominal: [force; 6],
            })))?;
        }
        if let Some(k) = self.cfg.joint_impedance {
            conn.setter(Request::SetJointImpedance(k))?;
        }
        if let Some(k) = self.cfg.cartesian_impedance {
            conn.setter(Request::SetCartesianImpedance(k))?;
        }
        *self.conn.lock().unwrap_or_else(|p| p.into_inner()) = Some(conn);
        Ok(())
    }

    fn read_state(&mut self) -> Result<ArmState, RobotError> {
        self.read_robot_state().map(|s| to_arm_state(&s))
    }

    fn limits(&self) -> &RobotLimits {
        &self.limits
    }

    fn start_cartesian_velocity(
        &mut self,
        config: &CartesianVelocityConfig,
    ) -> Result<Box<dyn MotionHandle>, RobotError> {
        Ok(Box::new(self.start_motion(config)?))
    }

    fn stop(&mut self) -> Result<(), RobotError> {
        if let Some(m) = &self.active {
            m.stop.store(true, Ordering::SeqCst);
            let deadline = Instant::now() + Duration::from_secs(5);
            while m.running.load(Ordering::SeqCst) {
                if Instant::now() > deadline {
                    return Err(RobotError::Network(
                        "motion did not finish within 5 s".into(),
                    ));
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        Ok(())
    }

    fn recover(&mut self) -> Result<(), RobotError> {
        self.with_conn(|c| c.setter(Request::AutomaticErrorRecovery))
    }
}

fn build(cfg: FrankaConfig, _ctx: &farl_core::BuildContext) -> farl_core::Result<Box<dyn Robot>> {
    Ok(Box::new(Franka::new(cfg)))
}

farl_core::register_robot!(
    "franka",
    "Franka Panda over the FCI-style protocol v5 (TCP service + 1 kHz UDP), client-side rate limiting",
    FrankaConfig,
    build
);
