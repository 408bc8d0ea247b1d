//! A mock Franka controller on loopback that speaks the FCI-style protocol byte for byte
//! (see docs/hardware.md): TCP service channel, 1 kHz UDP state stream, Panda kinematics with Cartesian
//! velocity integration (damped least squares), FCI-like command checks (id must echo the newest
//! state, NaN → InputErrorAborted, velocity/acceleration/jerk limits → reflex, 20 lost commands
//! → communication reflex) and the fault knobs of [`Faults`].
//!
//! Two clocks: [`MockMode::Lockstep`] advances one tick per received command (or immediately when
//! a fault means none can come), so tests are deterministic and fast; [`MockMode::FreeRunning`]
//! ticks every millisecond of wall time like a real controller.
//!
//! Only the connected client's address may command the robot; other datagrams are counted in
//! [`MockStats::foreign_packets`] and ignored.

mod faults;
pub mod scene;

pub use faults::{Burst, Faults, MotionTick, MAX_DATAGRAM};
pub use scene::{Disturbance, MockScene, MockSceneConfig, SceneStats};

use std::io::Write;
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use nalgebra::Vector6;
use rand::Rng;

use crate::franka::protocol::realtime::{error_name, ERR_CARTESIAN_REFLEX, ERR_COMMUNICATION};
use crate::franka::protocol::service::{FrameReader, Poll};
use crate::franka::protocol::{
    Command, ConnectStatus, ControllerModeState, MotionGeneratorMode, MotionGeneratorModeState,
    MoveStatus, Request, Response, RobotCommand, RobotMode, RobotState, SetterStatus, NUM_ERRORS,
    ROBOT_COMMAND_SIZE, ROBOT_STATE_SIZE,
};
use crate::kinematics::{self, PandaModel, Violation, DOF};
use crate::safety::MotionPeaks;

/// Consecutive lost commands after which the robot raises the communication reflex.
pub const MAX_LOST_COMMANDS: u64 = 20;

/// How the mock's clock advances.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MockMode {
    /// One tick per command (deterministic, as fast as the client).
    Lockstep,
    /// One tick per millisecond of wall time.
    FreeRunning,
}

/// Options of a mock server.
#[derive(Clone, Debug)]
pub struct MockConfig {
    /// Clock mode.
    pub mode: MockMode,
    /// Injected faults.
    pub faults: Faults,
    /// Seed of the random faults.
    pub seed: u64,
    /// Starting joint configuration.
    pub initial_q: [f64; DOF],
    /// Lockstep only: how long to wait for a command before counting it lost. Long, so that a
    /// stalled test machine never turns into lost commands (the lockstep results stay exact).
    pub lockstep_timeout: Duration,
    /// Address to listen on (use port 0 for an ephemeral port).
    pub listen: SocketAddr,
    /// A client that has not sent its Connect request this long after connecting is
    /// disconnected, so a stalled or half-open connection cannot hold the mock (it serves one
    /// client at a time). Default 5 s.
    pub handshake_timeout: Duration,
    /// A connected client silent on both TCP and UDP this long is disconnected. Default 300 s:
    /// long enough for a person to reset the scene between episodes.
    pub idle_timeout: Duration,
    /// Objects on the table, published as pose messages ([`scene`]; default none).
    pub scene: Option<MockSceneConfig>,
}

impl Default for MockConfig {
    fn default() -> Self {
        Self {
            mode: MockMode::Lockstep,
            faults: Faults::default(),
            seed: 0,
            initial_q: kinematics::READY_Q,
            lockstep_timeout: Duration::from_secs(10),
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            handshake_timeout: Duration::from_secs(5),
            idle_timeout: Duration::from_secs(300),
            scene: None,
        }
    }
}

/// Counters the mock keeps, for tests and the CLI.
#[derive(Clone, Debug, Default)]
pub struct MockStats {
    /// State datagrams sent (duplicates included).
    pub states_sent: u64,
    /// Commands from the client that decoded.
    pub commands_received: u64,
    /// Commands applied to the robot.
    pub commands_applied: u64,
    /// Motion ticks without a valid command.
    pub lost_commands: u64,
    /// Longest run of lost commands.
    pub max_consecutive_lost: u64,
    /// Commands whose id was not the newest state's.
    pub stale_id_commands: u64,
    /// Commands for states the robot sent while not in Move.
    pub commands_while_idle: u64,
    /// Datagrams from addresses other than the connected client.
    pub foreign_packets: u64,
    /// Datagrams from the client that did not decode.
    pub malformed_commands: u64,
    /// Peak commanded velocity/acceleration/jerk norms over all motions.
    pub peaks: MotionPeaks,
    /// Motions started.
    pub motions_started: u64,
    /// Motions finished with Success.
    pub motions_finished: u64,
    /// Names of the reasons of every reflex raised, in order.
    pub reflexes: Vec<Vec<String>>,
    /// Automatic error recoveries performed.
    pub recoveries: u64,
    /// Final status of the last motion.
    pub last_move_status: Option<MoveStatus>,
    /// Client sessions accepted.
    pub sessions: u64,
    /// Sessions ended because the client stalled (no Connect, or silent past the idle timeout).
    pub timed_out_sessions: u64,
    /// StopMove requests received.
    pub stop_moves: u64,
    /// Linear speed of the last command applied, m/s (0 once a motion has ramped down).
    pub last_commanded_speed: f64,
    /// What the scene has done (all zero without one).
    pub scene: SceneStats,
}

struct Shared {
    stop: AtomicBool,
    stats: Mutex<MockStats>,
}

/// A running mock server; stops when dropped.
pub struct MockFranka {
    tcp_addr: SocketAddr,
    udp_addr: SocketAddr,
    scene_control: Option<SocketAddr>,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl MockFranka {
    /// Binds the TCP and UDP sockets and starts serving on a background thread.
    pub fn start(cfg: MockConfig) -> std::io::Result<MockFranka> {
        cfg.faults
            .validate()
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
        let listener = TcpListener::bind(cfg.listen)?;
        listener.set_nonblocking(true)?;
        let udp = UdpSocket::bind(SocketAddr::new(cfg.listen.ip(), 0))?;
        let tcp_addr = listener.local_addr()?;
        let udp_addr = udp.local_addr()?;
        let scene = match &cfg.scene {
            Some(c) => {
                let hand = PandaModel::new(cfg.initial_q).pose().translation.vector;
                Some(MockScene::new(c.clone(), hand).map_err(std::io::Error::other)?)
            }
            None => None,
        };
        let scene_control = scene.as_ref().map(MockScene::control_addr);
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            stats: Mutex::new(MockStats::default()),
        });
        let sh = shared.clone();
        let thread = std::thread::Builder::new()
            .name("mock-franka".into())
            .spawn(move || serve(listener, udp, cfg, scene, sh))?;
        Ok(MockFranka {
            tcp_addr,
            udp_addr,
            scene_control,
            shared,
            thread: Some(thread),
        })
    }

    /// The TCP service address clients connect to.
    pub fn addr(&self) -> SocketAddr {
        self.tcp_addr
    }

    /// The UDP address states come from (commands must go here).
    pub fn udp_addr(&self) -> SocketAddr {
        self.udp_addr
    }

    /// Where the scene takes reset requests (`None` without a scene).
    pub fn scene_control(&self) -> Option<SocketAddr> {
        self.scene_control
    }

    /// A copy of the counters.
    pub fn stats(&self) -> MockStats {
        self.shared
            .stats
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Whether the server thread has ended.
    pub fn finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Blocks until the server thread ends (it serves until dropped: for the CLI).
    pub fn wait(mut self) {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for MockFranka {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn serve(
    listener: TcpListener,
    udp: UdpSocket,
    cfg: MockConfig,
    mut scene: Option<MockScene>,
    shared: Arc<Shared>,
) {
    let mut rng = farl_core::rng::rng_from_seed(cfg.seed);
    while !shared.stop.load(Ordering::SeqCst) {
        match listener.accept() {
            Ok((stream, peer)) => {
                shared
                    .stats
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .sessions += 1;
                let world = World {
                    rng: &mut rng,
                    scene: scene.as_mut(),
                };
                if let Err(e) =
                    Session::new(stream, peer, &udp, &cfg, &shared, world).and_then(|mut s| s.run())
                {
                    // The session ends on any socket error; the server keeps serving.
                    let _ = e;
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(1));
            }
            Err(_) => std::thread::sleep(Duration::from_millis(1)),
        }
    }
}

/// What outlives a client's session: the fault stream and the objects on the table.
struct World<'a> {
    rng: &'a mut farl_core::rng::FarlRng,
    scene: Option<&'a mut MockScene>,
}

/// The simulated arm.
struct Arm {
    model: PandaModel,
    mode: RobotMode,
    errors: [bool; NUM_ERRORS],
    reflex_reason: [bool; NUM_ERRORS],
}

struct Session<'a> {
    tcp: TcpStream,
    peer: SocketAddr,
    reader: FrameReader,
    udp: &'a UdpSocket,
    cfg: &'a MockConfig,
    shared: &'a Shared,
    rng: &'a mut farl_core::rng::FarlRng,
    scene: Option<&'a mut MockScene>,
    client_udp: Option<SocketAddr>,
    arm: Arm,
    tick: u64,
    move_id: Option<u32>,
    /// The controller the running Move asked for (reported in the state while it runs).
    controller: ControllerModeState,
    motion_tick: u64,
    /// Motions started in this mock's life.
    motions: u64,
    lost_run: u64,
    random_burst_left: u64,
    pending: Option<RobotCommand>,
    held: Option<Box<[u8; ROBOT_STATE_SIZE]>>,
    first_idle_id: u64,
    stream_stopped: bool,
    next_deadline: Instant,
    state_buf: Box<[u8; ROBOT_STATE_SIZE]>,
    /// When the client last sent a request or a command.
    last_heard: Instant,
}

impl<'a> Session<'a> {
    fn new(
        tcp: TcpStream,
        peer: SocketAddr,
        udp: &'a UdpSocket,
        cfg: &'a MockConfig,
        shared: &'a Shared,
        world: World<'a>,
    ) -> std::io::Result<Self> {
        tcp.set_nonblocking(true)?;
        tcp.set_nodelay(true)?;
        Ok(Session {
            tcp,
            peer,
            reader: FrameReader::default(),
            udp,
            cfg,
            shared,
            rng: world.rng,
            scene: world.scene,
            client_udp: None,
            arm: Arm {
                model: PandaModel::new(cfg.initial_q),
                mode: RobotMode::Idle,
                errors: [false; NUM_ERRORS],
                reflex_reason: [false; NUM_ERRORS],
            },
            tick: 0,
            move_id: None,
            controller: ControllerModeState::JointImpedance,
            motion_tick: 0,
            motions: 0,
            lost_run: 0,
            random_burst_left: 0,
            pending: None,
            held: None,
            first_idle_id: 0,
            stream_stopped: false,
            next_deadline: Instant::now(),
            state_buf: Box::new([0u8; ROBOT_STATE_SIZE]),
            last_heard: Instant::now(),
        })
    }

    fn stats(&self) -> std::sync::MutexGuard<'_, MockStats> {
        self.shared.stats.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn run(&mut self) -> std::io::Result<()> {
        while !self.shared.stop.load(Ordering::SeqCst) {
            if !self.poll_tcp()? {
                return Ok(());
            }
            if self.stalled() {
                self.stats().timed_out_sessions += 1;
                let _ = self.tcp.shutdown(Shutdown::Both);
                return Ok(());
            }
            if self.client_udp.is_none() {
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
            self.advance()?;
            self.poll_scene()?;
            if self.tcp_closed_by_fault() {
                let _ = self.tcp.shutdown(Shutdown::Both);
                return Ok(());
            }
            let expect_reply = self.send_state()?;
            self.collect_commands(expect_reply)?;
        }
        Ok(())
    }

    /// The client has not completed its handshake in time, or has gone silent.
    fn stalled(&self) -> bool {
        let limit = match self.client_udp {
            None => self.cfg.handshake_timeout,
            Some(_) => self.cfg.idle_timeout,
        };
        self.last_heard.elapsed() > limit
    }

    fn moving(&self) -> bool {
        self.arm.mode == RobotMode::Move
    }

    /// The scene's side of a loop: a tick of physics while the arm moves, reset requests, and
    /// its counters into the stats.
    fn poll_scene(&mut self) -> std::io::Result<()> {
        let Some(scene) = self.scene.as_deref_mut() else {
            return Ok(());
        };
        let hand = self.arm.model.pose().translation.vector;
        if self.arm.mode == RobotMode::Move {
            scene.tick(hand).map_err(std::io::Error::other)?;
        }
        scene.poll(hand).map_err(std::io::Error::other)?;
        let stats = scene.stats();
        self.stats().scene = stats;
        Ok(())
    }

    fn tcp_closed_by_fault(&self) -> bool {
        self.moving() && self.cfg.faults.tcp_close_at == Some(self.motion_tick)
    }

    /// Handles every complete service request; false when the client closed the connection.
    fn poll_tcp(&mut self) -> std::io::Result<bool> {
        loop {
            match self.reader.poll(&mut self.tcp)? {
                Poll::Closed => return Ok(false),
                Poll::Pending => return Ok(true),
                Poll::Frame(n) => {
                    self.last_heard = Instant::now();
                    let decoded = Request::decode(self.reader.frame(n));
                    self.reader.consume(n);
                    match decoded {
                        Ok((h, req)) => self.handle(h.command_id, req)?,
                        // A request we cannot parse ends the session, as a real controller would.
                        Err(_) => return Ok(false),
                    }
                }
            }
        }
    }

    fn reply(&mut self, id: u32, r: Response) -> std::io::Result<()> {
        let bytes = r.encode(id);
        // The stream is non-blocking; responses are tiny, so retry the rare partial write.
        let mut off = 0;
        while off < bytes.len() {
            match self.tcp.write(&bytes[off..]) {
                Ok(n) => off += n,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::yield_now(),
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }

    fn handle(&mut self, id: u32, req: Request) -> std::io::Result<()> {
        let f = &self.cfg.faults;
        match req {
            Request::Connect { version, udp_port } => {
                if version != f.version {
                    return self.reply(
                        id,
                        Response::Connect {
                            status: ConnectStatus::IncompatibleLibraryVersion,
                            version: f.version,
                        },
                    );
                }
                self.client_udp = Some(SocketAddr::new(self.peer.ip(), udp_port));
                self.next_deadline = Instant::now();
                self.reply(
                    id,
                    Response::Connect {
                        status: ConnectStatus::Success,
                        version: f.version,
                    },
                )
            }
            Request::Move(m) => {
                let status = if let Some(s) = f.reject_move {
                    Some(s)
                } else if self.client_udp.is_none() || self.arm.mode != RobotMode::Idle {
                    Some(MoveStatus::CommandNotPossibleRejected)
                } else if m.motion_generator_mode != MotionGeneratorMode::CartesianVelocity {
                    // This mock implements the Cartesian-velocity generator only.
                    Some(MoveStatus::InvalidArgumentRejected)
                } else {
                    None
                };
                if let Some(s) = status {
                    return self.reply(id, Response::Move(s));
                }
                self.arm.mode = RobotMode::Move;
                self.arm.model.reset_motion();
                self.move_id = Some(id);
                self.controller = m.controller_mode.into();
                self.motion_tick = 0;
                self.motions += 1;
                self.lost_run = 0;
                self.random_burst_left = 0;
                self.pending = None;
                self.stream_stopped = false;
                self.stats().motions_started += 1;
                self.reply(id, Response::Move(MoveStatus::MotionStarted))
            }
            Request::StopMove => {
                self.stats().stop_moves += 1;
                let status = if self.moving() {
                    self.end_motion(RobotMode::Idle, MoveStatus::Preempted)?;
                    SetterStatus::Success
                } else {
                    SetterStatus::CommandNotPossibleRejected
                };
                self.reply(id, Response::Status(Command::StopMove, status))
            }
            Request::AutomaticErrorRecovery => {
                let status = match self.arm.mode {
                    RobotMode::Move => SetterStatus::CommandNotPossibleRejected,
                    _ => {
                        self.arm.mode = RobotMode::Idle;
                        self.arm.errors = [false; NUM_ERRORS];
                        self.arm.model.reset_motion();
                        self.stats().recoveries += 1;
                        SetterStatus::Success
                    }
                };
                self.reply(
                    id,
                    Response::Status(Command::AutomaticErrorRecovery, status),
                )
            }
            other => {
                let finite = match &other {
                    Request::SetJointImpedance(k) => k.iter().all(|v| v.is_finite() && *v >= 0.0),
                    Request::SetCartesianImpedance(k) => {
                        k.iter().all(|v| v.is_finite() && *v >= 0.0)
                    }
                    Request::SetCollisionBehavior(c) => c
                        .lower_torque_thresholds_nominal
                        .iter()
                        .chain(c.upper_torque_thresholds_nominal.iter())
                        .all(|v| v.is_finite()),
                    _ => true,
                };
                let status = if self.moving() {
                    SetterStatus::CommandNotPossibleRejected
                } else if finite {
                    SetterStatus::Success
                } else {
                    SetterStatus::InvalidArgumentRejected
                };
                self.reply(id, Response::Status(other.command(), status))
            }
        }
    }

    /// Ends the running motion in `mode`, answering the Move with `status`.
    fn end_motion(&mut self, mode: RobotMode, status: MoveStatus) -> std::io::Result<()> {
        self.arm.mode = mode;
        self.first_idle_id = self.tick + 1;
        self.pending = None;
        {
            let mut s = self.stats();
            s.last_move_status = Some(status);
            if status == MoveStatus::Success {
                s.motions_finished += 1;
            }
        }
        if let Some(id) = self.move_id.take() {
            self.reply(id, Response::Move(status))?;
        }
        Ok(())
    }

    fn reflex(&mut self, bits: &[usize]) -> std::io::Result<()> {
        self.arm.reflex_reason = [false; NUM_ERRORS];
        for &b in bits {
            self.arm.errors[b] = true;
            self.arm.reflex_reason[b] = true;
        }
        self.arm.model.reset_motion();
        self.stats()
            .reflexes
            .push(bits.iter().map(|&b| error_name(b)).collect());
        self.end_motion(RobotMode::Reflex, MoveStatus::ReflexAborted)
    }

    /// One robot cycle: apply (or miss) the command for the previous state, integrate the arm.
    fn advance(&mut self) -> std::io::Result<()> {
        self.tick += 1;
        if !self.moving() {
            return Ok(());
        }
        let f = &self.cfg.faults;
        let t = self.motion_tick;
        self.motion_tick += 1;
        let scheduled = f
            .reflexes
            .iter()
            .any(|r| r.motion + 1 == self.motions && r.tick == t);
        if f.reflex_at == Some(t) || scheduled {
            return self.reflex(&[ERR_CARTESIAN_REFLEX]);
        }
        if f.user_stop_at == Some(t) {
            return self.end_motion(RobotMode::UserStopped, MoveStatus::EmergencyAborted);
        }
        if t == 0 {
            // The first state of a motion has no command to answer yet.
            return Ok(());
        }
        match self.pending.take() {
            Some(cmd) => {
                self.lost_run = 0;
                let v = Vector6::from_column_slice(&cmd.o_dp_ee_c);
                let (peaks, outcome) = self.arm.model.command(&v);
                {
                    let mut s = self.stats();
                    s.commands_applied += 1;
                    s.peaks.max(&peaks);
                    s.last_commanded_speed = v.fixed_rows::<3>(0).norm();
                }
                match outcome {
                    Err(Violation::NotFinite) => {
                        self.end_motion(RobotMode::Idle, MoveStatus::InputErrorAborted)
                    }
                    Err(v) => self.reflex(&[v.error_bit().expect("reflex violations have a bit")]),
                    Ok(()) if cmd.motion_generation_finished => {
                        self.end_motion(RobotMode::Idle, MoveStatus::Success)
                    }
                    Ok(()) => Ok(()),
                }
            }
            None => {
                self.lost_run += 1;
                {
                    let mut s = self.stats();
                    s.lost_commands += 1;
                    s.max_consecutive_lost = s.max_consecutive_lost.max(self.lost_run);
                }
                if self.lost_run >= MAX_LOST_COMMANDS {
                    return self.reflex(&[ERR_COMMUNICATION]);
                }
                match self.arm.model.coast() {
                    Ok(()) => Ok(()),
                    Err(v) => self.reflex(&[v.error_bit().expect("coasting cannot be non-finite")]),
                }
            }
        }
    }

    fn build_state(&self) -> RobotState {
        let mut s = RobotState {
            message_id: self.tick,
            ..RobotState::default()
        };
        let m = &self.arm.model;
        s.q = m.q;
        s.q_d = m.q;
        s.theta = m.q;
        let pose = m.pose();
        s.o_t_ee = kinematics::to_column_major(&pose);
        s.o_t_ee_d = s.o_t_ee;
        s.o_t_ee_c = s.o_t_ee;
        s.f_t_ee = kinematics::to_column_major(&m.tool);
        s.f_t_ne = s.f_t_ee;
        s.o_dp_ee_c.copy_from_slice(m.deriv.v.as_slice());
        s.o_dp_ee_d = s.o_dp_ee_c;
        s.o_ddp_ee_c.copy_from_slice(m.deriv.a.as_slice());
        s.o_ddp_o = [0.0, 0.0, -9.81];
        s.m_ee = 0.73;
        s.robot_mode = self.arm.mode;
        s.errors = self.arm.errors;
        s.reflex_reason = self.arm.reflex_reason;
        if self.moving() {
            s.motion_generator_mode = MotionGeneratorModeState::CartesianVelocity;
            // The controller the Move asked for, as a real controller reports it.
            s.controller_mode = self.cfg.faults.report_controller.unwrap_or(self.controller);
        } else {
            s.motion_generator_mode = MotionGeneratorModeState::Idle;
            s.controller_mode = ControllerModeState::JointImpedance;
        }
        let lost = self.lost_run.min(100) as f64;
        s.control_command_success_rate = 1.0 - lost / 100.0;
        s
    }

    /// Sends this tick's state through the faults; true when a state the client can answer was
    /// delivered.
    fn send_state(&mut self) -> std::io::Result<bool> {
        let Some(to) = self.client_udp else {
            return Ok(false);
        };
        let f = &self.cfg.faults;
        let t = self.motion_tick.saturating_sub(1);
        let moving = self.moving();
        if moving && f.stop_stream_at.is_some_and(|at| t >= at) {
            self.stream_stopped = true;
        }
        if self.stream_stopped {
            return Ok(false);
        }
        if f.delay_us > 0 {
            std::thread::sleep(Duration::from_micros(f.delay_us));
        }
        let state = self.build_state();
        state.encode(&mut self.state_buf);
        if moving {
            if let Some((at, len)) = f.malformed_state_at {
                if at == t {
                    // `len` is at most a datagram (checked when the mock starts).
                    let junk = vec![0u8; len.min(faults::MAX_DATAGRAM)];
                    self.udp.send_to(&junk, to)?;
                    return Ok(false);
                }
            }
            let drop = Faults::in_burst(&f.state_bursts, t) || self.rng.gen_bool(f.state_drop_prob);
            let reorder = self.rng.gen_bool(f.reorder_prob);
            let duplicate = self.rng.gen_bool(f.duplicate_prob);
            if drop {
                return Ok(false);
            }
            if reorder && self.held.is_none() {
                self.held = Some(self.state_buf.clone());
                return Ok(false);
            }
            self.udp.send_to(&self.state_buf[..], to)?;
            let mut sent = 1;
            if let Some(old) = self.held.take() {
                self.udp.send_to(&old[..], to)?;
                sent += 1;
            }
            if duplicate {
                self.udp.send_to(&self.state_buf[..], to)?;
                sent += 1;
            }
            self.stats().states_sent += sent;
            Ok(true)
        } else {
            self.held = None;
            self.udp.send_to(&self.state_buf[..], to)?;
            self.stats().states_sent += 1;
            Ok(false)
        }
    }

    /// Receives commands until the tick ends: in lockstep until the command for this state
    /// arrived (when one can come), free-running until the next millisecond.
    fn collect_commands(&mut self, expect_reply: bool) -> std::io::Result<()> {
        let lockstep = self.cfg.mode == MockMode::Lockstep;
        let start = Instant::now();
        self.next_deadline += Duration::from_millis(1);
        let now = Instant::now();
        if self.next_deadline < now {
            // Fell behind (a loaded machine): resynchronise rather than burst to catch up.
            self.next_deadline = now;
        }
        let mut buf = [0u8; ROBOT_COMMAND_SIZE + 1];
        // SO_RCVTIMEO is rounded to scheduler ticks (4 ms on many kernels), too coarse for a
        // 1 ms cycle: only the lockstep wait for a reply blocks in the kernel; the other waits
        // poll a non-blocking socket with short sleeps (nanosleep is precise).
        let blocking = lockstep && expect_reply;
        let deadline = if blocking {
            start + self.cfg.lockstep_timeout
        } else if lockstep {
            start + Duration::from_millis(1)
        } else {
            self.next_deadline
        };
        self.udp.set_nonblocking(!blocking)?;
        if blocking {
            // Wake up now and then to notice a shutdown while the client is silent.
            self.udp.set_read_timeout(Some(
                self.cfg.lockstep_timeout.min(Duration::from_millis(50)),
            ))?;
        }
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Ok(());
            }
            let (n, from) = match self.udp.recv_from(&mut buf) {
                Ok(x) => x,
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    if blocking {
                        if self.shared.stop.load(Ordering::SeqCst) {
                            return Ok(());
                        }
                        // A controller answers service requests whatever the UDP channel does:
                        // a client that gave up on the motion stops it over TCP (StopMove).
                        if !self.poll_tcp()? || !self.moving() {
                            return Ok(());
                        }
                        continue;
                    }
                    std::thread::sleep((deadline - now).min(Duration::from_micros(50)));
                    continue;
                }
                // Linux reports an earlier ICMP "port unreachable" here; not fatal.
                Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => continue,
                Err(e) => return Err(e),
            };
            if Some(from) != self.client_udp {
                self.stats().foreign_packets += 1;
                continue;
            }
            let Ok(cmd) = RobotCommand::decode(&buf[..n]) else {
                self.stats().malformed_commands += 1;
                continue;
            };
            self.stats().commands_received += 1;
            self.last_heard = Instant::now();
            if !self.moving() {
                if cmd.message_id >= self.first_idle_id {
                    self.stats().commands_while_idle += 1;
                }
                continue;
            }
            if cmd.message_id != self.tick {
                self.stats().stale_id_commands += 1;
                continue;
            }
            if self.pending.is_some() {
                continue;
            }
            let f = &self.cfg.faults;
            let t = self.motion_tick.saturating_sub(1);
            // A random burst starts only after an answered tick, so bursts never merge into a
            // longer run than `random_burst_len`.
            if self.random_burst_left == 0
                && self.lost_run == 0
                && f.random_burst_len > 0
                && self.rng.gen_bool(f.random_burst_prob)
            {
                self.random_burst_left = f.random_burst_len;
            }
            let mut dropped =
                Faults::in_burst(&f.command_bursts, t) || self.rng.gen_bool(f.command_drop_prob);
            if self.random_burst_left > 0 {
                self.random_burst_left -= 1;
                dropped = true;
            }
            if !dropped {
                self.pending = Some(cmd);
            }
            if lockstep {
                return Ok(());
            }
        }
    }
}
