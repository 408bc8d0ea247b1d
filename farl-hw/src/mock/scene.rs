//! The objects on the mock's table: a FailureBench Franka twin whose hand follows the mock arm's
//! own hand, published as the `perception` estimator's pose messages, so a client on the mock
//! sees the scene the way it sees one through a camera. The scene outlives episodes (objects stay
//! where the arm left them); the `mock-scene` operator puts it back after a failure by a reset
//! request on the scene's control socket, as a person would. A disturbance knob moves the
//! obstacle now and then, like franka-disturbed-push's person moving the flower.
//!
//! ## Control messages (JSON, one per datagram)
//!
//! - request `{"v": 1, "reset": K}`: re-place the scene at the layout of episode seed `K` (the
//!   twin's layout for that seed, so a session on the mock meets the twin's episodes); reply
//!   `{"v": 1, "reset": K, "done": true}` once the new poses are published.

use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use farl_core::rng::{derive_seed, rng_from_seed, FarlRng};
use farl_core::Env;
use nalgebra::Vector3;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::env::estimator::{follow_action, franka_twin, from_scene, scene_vector};
use crate::env::perception::POSE_MESSAGE_VERSION;
use crate::env::TaskFrame;

/// Poses are also sent this often while the arm rests (a detector publishes whatever moves).
const PUBLISH_EVERY: Duration = Duration::from_millis(50);

/// The obstacle moved by a person now and then.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Disturbance {
    /// Mean scene seconds between moves (each gap is drawn uniformly in [½, 3⁄2] of it).
    pub every_secs: f64,
    /// How far a move shifts the obstacle on the table, metres (a random direction).
    pub distance: f64,
}

impl std::str::FromStr for Disturbance {
    type Err = String;

    /// `EVERY_SECS:METRES`, both finite and positive (the distance at most 0.3 m).
    fn from_str(s: &str) -> Result<Self, String> {
        let (every, dist) = s
            .split_once(':')
            .ok_or_else(|| format!("`{s}`: expected EVERY_SECS:METRES"))?;
        let num = |v: &str, what: &str| -> Result<f64, String> {
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x > 0.0)
                .ok_or_else(|| format!("`{s}`: {what} must be a positive number"))
        };
        let d = Disturbance {
            every_secs: num(every, "EVERY_SECS")?,
            distance: num(dist, "METRES")?,
        };
        if d.distance > 0.3 {
            return Err(format!("`{s}`: METRES must be at most 0.3"));
        }
        Ok(d)
    }
}

/// Options of the mock's scene.
#[derive(Clone, Debug)]
pub struct MockSceneConfig {
    /// The Franka twin on the table (`franka-fragile-push-wall`, ...).
    pub task: String,
    /// Where the pose messages go (the `perception` estimator's `listen` address).
    pub poses_to: SocketAddr,
    /// Where reset requests are received.
    pub control: SocketAddr,
    /// Seed of the first layout and of the disturbances.
    pub seed: u64,
    /// The obstacle moved now and then (none by default).
    pub disturbance: Option<Disturbance>,
}

/// What the scene has done, for the mock's report.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SceneStats {
    /// Control periods of physics run.
    pub steps: u64,
    /// Resets requested by the operator.
    pub resets: u64,
    /// Times the obstacle was moved.
    pub disturbances: u64,
}

#[derive(Serialize, Deserialize)]
struct ControlMessage {
    v: u32,
    reset: u64,
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    done: bool,
}

/// The scene (see the module docs).
pub struct MockScene {
    env: farl_envs::FailureBench,
    frame: TaskFrame,
    action: Vec<f32>,
    obs: Vec<f32>,
    cfg: MockSceneConfig,
    poses: UdpSocket,
    control: UdpSocket,
    ticks_per_step: u64,
    ticks: u64,
    started: Instant,
    last_publish: Instant,
    rng: FarlRng,
    next_disturbance: f64,
    stats: SceneStats,
}

impl MockScene {
    /// Builds the scene at layout 0 with the hand at `hand_base` (robot base frame) and binds
    /// its sockets.
    pub fn new(cfg: MockSceneConfig, hand_base: Vector3<f64>) -> farl_core::Result<Self> {
        let env = franka_twin(&cfg.task)?;
        let spec = env.spec().clone();
        let io = |what: &str, e| farl_core::Error::io(what, e);
        let poses = UdpSocket::bind("127.0.0.1:0").map_err(|e| io("mock scene pose socket", e))?;
        let control = UdpSocket::bind(cfg.control)
            .map_err(|e| io(&format!("mock scene control {}", cfg.control), e))?;
        control
            .set_nonblocking(true)
            .map_err(|e| io("mock scene control", e))?;
        let mut scene = Self {
            env,
            frame: TaskFrame::failurebench_table(),
            action: vec![0.0; spec.act_dim],
            obs: vec![0.0; spec.obs_dim],
            ticks_per_step: (1000.0 / spec.control_hz.max(1.0)).round().max(1.0) as u64,
            ticks: 0,
            started: Instant::now(),
            last_publish: Instant::now(),
            rng: rng_from_seed(derive_seed(cfg.seed, u64::MAX)),
            next_disturbance: 0.0,
            stats: SceneStats::default(),
            poses,
            control,
            cfg,
        };
        scene.schedule_disturbance();
        let first = scene.cfg.seed;
        scene.reset(first, hand_base)?;
        Ok(scene)
    }

    /// The address reset requests are received on.
    pub fn control_addr(&self) -> SocketAddr {
        self.control.local_addr().unwrap_or(self.cfg.control)
    }

    /// What the scene has done so far.
    pub fn stats(&self) -> SceneStats {
        self.stats
    }

    /// The object's position (task frame).
    pub fn object(&self) -> Vector3<f64> {
        from_scene(self.env.object_position())
    }

    /// One millisecond of the arm with its hand at `hand_base`: every control period the
    /// scene's hand follows it for one period of physics and the poses are published.
    pub fn tick(&mut self, hand_base: Vector3<f64>) -> farl_core::Result<()> {
        self.ticks += 1;
        if !self.ticks.is_multiple_of(self.ticks_per_step) {
            return Ok(());
        }
        let hand = self.frame.to_task(&hand_base);
        follow_action(&self.env, hand, &mut self.action);
        self.env.advance_physics(&self.action)?;
        self.stats.steps += 1;
        self.disturb();
        self.publish();
        Ok(())
    }

    /// Answers reset requests (the hand at `hand_base`) and publishes the poses if none went
    /// out lately; call often (every loop of the mock).
    pub fn poll(&mut self, hand_base: Vector3<f64>) -> farl_core::Result<()> {
        let mut buf = [0u8; 512];
        while let Ok((n, from)) = self.control.recv_from(&mut buf) {
            // Anything that is not a reset request is ignored, as a foreign datagram is.
            let Ok(msg) = serde_json::from_slice::<ControlMessage>(&buf[..n]) else {
                continue;
            };
            if msg.v != POSE_MESSAGE_VERSION || msg.done {
                continue;
            }
            self.reset(msg.reset, hand_base)?;
            self.stats.resets += 1;
            let reply = ControlMessage {
                v: POSE_MESSAGE_VERSION,
                reset: msg.reset,
                done: true,
            };
            let bytes = serde_json::to_vec(&reply).expect("serialisable");
            let _ = self.control.send_to(&bytes, from);
        }
        if self.last_publish.elapsed() >= PUBLISH_EVERY {
            self.publish();
        }
        Ok(())
    }

    /// The layout of episode seed `k`, the hand where the arm's is; published at once.
    fn reset(&mut self, k: u64, hand_base: Vector3<f64>) -> farl_core::Result<()> {
        self.env.reset(k, &mut self.obs)?;
        let object = self.env.layout().object;
        let hand = scene_vector(self.frame.to_task(&hand_base));
        self.env.place(hand, object, &mut self.obs)?;
        self.publish();
        Ok(())
    }

    fn scene_secs(&self) -> f64 {
        self.stats.steps as f64 / self.env.spec().control_hz.max(1.0) as f64
    }

    fn schedule_disturbance(&mut self) {
        if let Some(d) = self.cfg.disturbance {
            self.next_disturbance = self.scene_secs() + d.every_secs * self.rng.gen_range(0.5..1.5);
        }
    }

    /// Moves the obstacle when a disturbance is due.
    fn disturb(&mut self) {
        let (Some(d), Some(at)) = (self.cfg.disturbance, self.env.scene().obstacle_position())
        else {
            return;
        };
        if self.scene_secs() < self.next_disturbance {
            return;
        }
        let angle = self.rng.gen_range(0.0..std::f64::consts::TAU);
        let shift = Vector3::new(angle.cos(), angle.sin(), 0.0) * d.distance;
        self.env.move_obstacle(scene_vector(from_scene(at) + shift));
        self.stats.disturbances += 1;
        self.schedule_disturbance();
    }

    /// Sends the object's (and the obstacle's) pose; a lost datagram is what a detector's
    /// dropped frame is.
    fn publish(&mut self) {
        let t = self.started.elapsed().as_secs_f64();
        let line = |id: &str, p: farl_envs::Vector| {
            format!(
                "{{\"v\":{POSE_MESSAGE_VERSION},\"t\":{t:.6},\"id\":\"{id}\",\"p\":[{},{},{}],\"c\":1.0}}\n",
                p.x, p.y, p.z
            )
        };
        let mut text = line("object", self.env.object_position());
        if let Some(o) = self.env.scene().obstacle_position() {
            text.push_str(&line("obstacle", o));
        }
        let _ = self.poses.send_to(text.as_bytes(), self.cfg.poses_to);
        self.last_publish = Instant::now();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::perception::{PerceptionConfig, PoseReceiver};

    const TASK: &str = "franka-fragile-push-wall";

    /// A scene publishing to a receiver of its own, the hand at the twins' start.
    fn scene(disturbance: Option<Disturbance>) -> (MockScene, PoseReceiver, TaskFrame) {
        let receiver = PoseReceiver::bind(&PerceptionConfig {
            listen: "127.0.0.1:0".into(),
            ..PerceptionConfig::default()
        })
        .unwrap();
        let cfg = MockSceneConfig {
            task: TASK.into(),
            poses_to: receiver.addr().parse().unwrap(),
            control: "127.0.0.1:0".parse().unwrap(),
            seed: 4,
            disturbance,
        };
        let frame = TaskFrame::failurebench_table();
        let start = frame.to_base(&from_scene(farl_envs::tasks::HAND_START));
        (MockScene::new(cfg, start).unwrap(), receiver, frame)
    }

    /// The published pose of `id`, once it has arrived.
    fn received(r: &mut PoseReceiver, id: &str) -> Vector3<f64> {
        for _ in 0..200 {
            r.drain().unwrap();
            if let Some(p) = r.any(id) {
                return p;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        panic!("no `{id}` pose arrived");
    }

    #[test]
    fn the_arm_pushing_through_the_object_moves_it_and_the_poses_say_so() {
        let (mut s, mut r, frame) = scene(None);
        let start = s.object();
        assert!((received(&mut r, "object") - start).norm() < 1e-6);
        assert!(r.any("obstacle").is_some(), "the wall is published too");
        // The hand sweeps from behind the object through it, at table height, over 2 s.
        let behind = start - Vector3::new(0.0, 0.12, 0.0);
        let path = |k: usize| {
            let mut p = behind + Vector3::new(0.0, 0.3 * k as f64 / 2000.0, 0.0);
            p.z = start.z;
            frame.to_base(&p)
        };
        for k in 0..2000 {
            s.tick(path(k)).unwrap();
        }
        let moved = s.object();
        assert!(moved.y > start.y + 0.05, "{start} → {moved}");
        assert_eq!(s.stats().steps, 10);
        std::thread::sleep(Duration::from_millis(20));
        assert!((received(&mut r, "object") - moved).norm() < 1e-5);
    }

    #[test]
    fn a_reset_request_puts_the_layout_back_and_is_answered() {
        let (mut s, mut r, frame) = scene(None);
        let home = frame.to_base(&from_scene(farl_envs::tasks::HAND_START));
        let client = UdpSocket::bind("127.0.0.1:0").unwrap();
        client
            .set_read_timeout(Some(Duration::from_secs(2)))
            .unwrap();
        client
            .send_to(br#"{"v":1,"reset":77}"#, s.control_addr())
            .unwrap();
        // A foreign datagram is ignored.
        client.send_to(b"hello", s.control_addr()).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        s.poll(home).unwrap();
        let mut buf = [0u8; 128];
        let (n, _) = client.recv_from(&mut buf).unwrap();
        assert_eq!(&buf[..n], br#"{"v":1,"reset":77,"done":true}"#);
        assert_eq!(s.stats().resets, 1);
        let mut twin = farl_envs::FailureBench::by_name(TASK).unwrap();
        let mut obs = vec![0.0; twin.spec().obs_dim];
        twin.reset(77, &mut obs).unwrap();
        let expected = from_scene(twin.layout().object);
        assert!(
            (s.object() - expected).norm() < 1e-6,
            "the twin's layout of seed 77"
        );
        std::thread::sleep(Duration::from_millis(20));
        assert!((received(&mut r, "object") - expected).norm() < 1e-5);
    }

    #[test]
    fn the_disturbance_moves_the_obstacle_by_its_distance() {
        let d = Disturbance {
            every_secs: 1.0,
            distance: 0.05,
        };
        let (mut s, _r, frame) = scene(Some(d));
        let home = frame.to_base(&from_scene(farl_envs::tasks::HAND_START));
        let before = from_scene(s.env.scene().obstacle_position().unwrap());
        // 3 scene seconds: the gaps are 0.5–1.5 s.
        for _ in 0..3000 {
            s.tick(home).unwrap();
        }
        let moves = s.stats().disturbances;
        assert!((2..=6).contains(&moves), "{moves} moves");
        let after = from_scene(s.env.scene().obstacle_position().unwrap());
        assert!(
            (after - before).norm() > 1e-3 && (after - before).norm() <= 0.05 * moves as f64 + 1e-4
        );
        assert!("2:0.05".parse::<Disturbance>().is_ok());
        for bad in ["2", "0:0.05", "2:-1", "nan:0.1", "2:0.5"] {
            assert!(bad.parse::<Disturbance>().is_err(), "{bad}");
        }
    }
}
