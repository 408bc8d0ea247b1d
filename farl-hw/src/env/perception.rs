//! The `perception` estimator: object poses from another process (a camera and a detector, as
//! the paper's RealSense + YOLOv8 + colour filtering), received over UDP, scored by the task's
//! own rules on the measured state ([`farl_envs::FailureBench::observe`]).
//!
//! ## The pose message, version 1
//!
//! One JSON object per line; a datagram carries one or more lines:
//!
//! ```json
//! {"v": 1, "t": 12.345, "id": "object", "p": [0.02, 0.61, 0.02], "q": [1, 0, 0, 0], "c": 0.93}
//! ```
//!
//! | field | meaning |
//! |---|---|
//! | `v` | message version: 1 |
//! | `t` | the sender's timestamp, seconds (any clock; per id it must not go back) |
//! | `id` | `object` (the task's puck or ball) or `obstacle` (the wall, vase or block, when it can move) |
//! | `p` | position in the task frame, metres: 3 finite numbers within 10 m |
//! | `q` | optional orientation quaternion `[w, x, y, z]` (read, not used by the position-only twins) |
//! | `c` | optional detection confidence in [0, 1]; poses below [`PerceptionConfig::min_confidence`] are dropped |
//!
//! A message that breaks these rules is an error naming the field and the sender, which ends
//! the step (the arm stops): wiring mistakes show at once instead of as a silently wrong scene.
//!
//! ## Stale poses
//!
//! Freshness is judged by when a pose *arrived* (the two clocks need not agree): the object's
//! pose must be at most [`PerceptionConfig::max_age_ms`] old at every reset and step. A stale one
//! is an error ([`PerceptionError::Stale`]); `RobotEnv` stops the arm's motion before
//! reporting it, and never scores the step with the old pose.

use std::collections::HashMap;
use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use farl_core::{EnvSpec, Error, Result, StepResult};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::estimator::{franka_twin, scene_vector, TwinGeometry};
use super::StateEstimator;

/// The pose message version this build reads.
pub const POSE_MESSAGE_VERSION: u32 = 1;

/// Object ids the estimator reads.
pub const OBJECT_IDS: &[&str] = &["object", "obstacle"];

/// Options of the `perception` estimator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerceptionConfig {
    /// UDP address to receive pose messages on (default `127.0.0.1:5005`).
    pub listen: String,
    /// A pose older than this (since it arrived) is stale, ms (default 500: the paper's detector
    /// ran at ~5 Hz, so this is about two missed frames).
    pub max_age_ms: u64,
    /// Poses with a lower confidence are dropped (default 0.5).
    pub min_confidence: f32,
    /// How long a reset waits for the first fresh object pose, ms (default 2000).
    pub reset_wait_ms: u64,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:5005".into(),
            max_age_ms: 500,
            min_confidence: 0.5,
            reset_wait_ms: 2000,
        }
    }
}

impl PerceptionConfig {
    /// Refuses a confidence outside [0, 1] (or NaN) and a zero age or wait, before any socket
    /// is bound.
    pub fn validate(&self) -> Result<()> {
        let c = farl_core::validate::Checker::new("estimator `perception`");
        c.in_range("min_confidence", self.min_confidence, 0.0, 1.0)?;
        c.count("max_age_ms", self.max_age_ms as usize, 1, 3_600_000)?;
        c.count("reset_wait_ms", self.reset_wait_ms as usize, 1, 3_600_000)
    }
}

/// What can go wrong with perception.
#[derive(Debug, thiserror::Error)]
pub enum PerceptionError {
    /// A message broke the format.
    #[error("pose message from {from}: {reason}")]
    BadMessage {
        /// The sender.
        from: SocketAddr,
        /// What was wrong.
        reason: String,
    },
    /// The object's pose is too old (or never came).
    #[error("the `{id}` pose is stale: {age}, older than the {max_age_ms} ms allowed (is the pose sender running?); the arm was stopped")]
    Stale {
        /// Which object.
        id: String,
        /// How old it is, in words (`never received` or `812 ms`).
        age: String,
        /// The limit.
        max_age_ms: u64,
    },
    /// The socket failed.
    #[error("pose socket {addr}: {source}")]
    Socket {
        /// Its address.
        addr: String,
        /// The error.
        #[source]
        source: std::io::Error,
    },
}

fn perception(e: PerceptionError) -> Error {
    Error::component("estimator `perception`", e)
}

/// One message as sent.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PoseMessage {
    v: u32,
    t: f64,
    id: String,
    p: Vec<f64>,
    #[serde(default)]
    q: Option<Vec<f64>>,
    #[serde(default)]
    c: Option<f64>,
}

/// The latest accepted pose of one object.
#[derive(Clone, Copy, Debug)]
struct Seen {
    position: Vector3<f64>,
    sent: f64,
    arrived: Instant,
}

/// Receives and checks pose messages; keeps the latest pose per object.
pub struct PoseReceiver {
    socket: UdpSocket,
    addr: String,
    min_confidence: f64,
    latest: HashMap<String, Seen>,
    buf: Vec<u8>,
}

impl PoseReceiver {
    /// Binds `cfg.listen`.
    pub fn bind(cfg: &PerceptionConfig) -> Result<Self> {
        let socket_error = |source| {
            perception(PerceptionError::Socket {
                addr: cfg.listen.clone(),
                source,
            })
        };
        let socket = UdpSocket::bind(&cfg.listen).map_err(socket_error)?;
        socket.set_nonblocking(true).map_err(socket_error)?;
        Ok(Self {
            addr: socket
                .local_addr()
                .map(|a| a.to_string())
                .unwrap_or_else(|_| cfg.listen.clone()),
            socket,
            min_confidence: cfg.min_confidence as f64,
            latest: HashMap::new(),
            buf: vec![0; 65_536],
        })
    }

    /// The address it receives on.
    pub fn addr(&self) -> &str {
        &self.addr
    }

    /// Reads every datagram waiting; a bad message is an error.
    pub fn drain(&mut self) -> Result<()> {
        loop {
            match self.socket.recv_from(&mut self.buf) {
                Ok((n, from)) => {
                    let arrived = Instant::now();
                    let text = String::from_utf8_lossy(&self.buf[..n]).into_owned();
                    for line in text.lines().filter(|l| !l.trim().is_empty()) {
                        self.accept(line, arrived).map_err(|reason| {
                            perception(PerceptionError::BadMessage { from, reason })
                        })?;
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(()),
                Err(source) => {
                    return Err(perception(PerceptionError::Socket {
                        addr: self.addr.clone(),
                        source,
                    }))
                }
            }
        }
    }

    /// Checks one line and keeps its pose.
    fn accept(&mut self, line: &str, arrived: Instant) -> std::result::Result<(), String> {
        let m: PoseMessage = serde_json::from_str(line).map_err(|e| {
            format!(
                "not a pose message ({e}): `{}`",
                line.chars().take(120).collect::<String>()
            )
        })?;
        if m.v != POSE_MESSAGE_VERSION {
            return Err(format!(
                "message version {}, this farl reads version {POSE_MESSAGE_VERSION}",
                m.v
            ));
        }
        if !OBJECT_IDS.contains(&m.id.as_str()) {
            return Err(format!(
                "unknown id `{}`; known: {}",
                m.id,
                OBJECT_IDS.join(", ")
            ));
        }
        if !m.t.is_finite() {
            return Err(format!("`t` is {}", m.t));
        }
        let position = match m.p.as_slice() {
            [x, y, z] if [x, y, z].iter().all(|v| v.is_finite() && v.abs() <= 10.0) => {
                Vector3::new(*x, *y, *z)
            }
            _ => {
                return Err(format!(
                    "`p` must be 3 finite numbers within 10 m, got {:?}",
                    m.p
                ))
            }
        };
        if let Some(q) = &m.q {
            let norm: f64 = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            if q.len() != 4 || !q.iter().all(|v| v.is_finite()) || (norm - 1.0).abs() > 0.01 {
                return Err(format!(
                    "`q` must be a unit quaternion [w, x, y, z], got {q:?}"
                ));
            }
        }
        let confidence = m.c.unwrap_or(1.0);
        if !(0.0..=1.0).contains(&confidence) {
            return Err(format!("`c` must be in [0, 1], got {confidence}"));
        }
        if let Some(prev) = self.latest.get(&m.id) {
            if m.t < prev.sent {
                return Err(format!(
                    "`t` went back for `{}`: {} after {}",
                    m.id, m.t, prev.sent
                ));
            }
        }
        if confidence >= self.min_confidence {
            self.latest.insert(
                m.id,
                Seen {
                    position,
                    sent: m.t,
                    arrived,
                },
            );
        }
        Ok(())
    }

    /// The latest pose of `id`, if it arrived at most `max_age` ago at `now`.
    fn fresh(
        &self,
        id: &str,
        now: Instant,
        max_age: Duration,
    ) -> std::result::Result<Vector3<f64>, PerceptionError> {
        match self.latest.get(id) {
            Some(s) if now.duration_since(s.arrived) <= max_age => Ok(s.position),
            seen => Err(PerceptionError::Stale {
                id: id.to_string(),
                age: seen.map_or("never received".into(), |s| {
                    format!("{} ms", now.duration_since(s.arrived).as_millis())
                }),
                max_age_ms: max_age.as_millis() as u64,
            }),
        }
    }

    /// The latest pose of `id` whatever its age (the obstacle, which is optional).
    pub(crate) fn any(&self, id: &str) -> Option<Vector3<f64>> {
        self.latest.get(id).map(|s| s.position)
    }
}

/// The estimator (see the module docs).
pub struct PerceivedScene {
    env: farl_envs::FailureBench,
    receiver: PoseReceiver,
    max_age: Duration,
    reset_wait: Duration,
}

impl PerceivedScene {
    /// Scores Franka twin `task` on poses received as `cfg` says.
    pub fn new(task: &str, cfg: &PerceptionConfig) -> Result<Self> {
        cfg.validate()?;
        let env = franka_twin(task)?;
        Ok(Self {
            env,
            receiver: PoseReceiver::bind(cfg)?,
            max_age: Duration::from_millis(cfg.max_age_ms),
            reset_wait: Duration::from_millis(cfg.reset_wait_ms),
        })
    }

    /// The address poses are received on.
    pub fn addr(&self) -> &str {
        self.receiver.addr()
    }

    /// Reads the socket; the fresh object position, or a stale error.
    fn object(&mut self) -> Result<Vector3<f64>> {
        self.receiver.drain()?;
        self.receiver
            .fresh("object", Instant::now(), self.max_age)
            .map_err(perception)
    }
}

impl StateEstimator for PerceivedScene {
    fn spec(&self) -> &EnvSpec {
        farl_core::Env::spec(&self.env)
    }

    fn hand_start(&self) -> Vector3<f64> {
        TwinGeometry.hand_start()
    }

    fn speed_per_action(&self) -> f64 {
        TwinGeometry.speed_per_action()
    }

    fn workspace(&self) -> (Vector3<f64>, Vector3<f64>) {
        TwinGeometry.workspace()
    }

    fn check_fresh(&mut self) -> Result<()> {
        self.object().map(|_| ())
    }

    fn reset(&mut self, seed: u64, hand: Vector3<f64>, obs_out: &mut [f32]) -> Result<()> {
        // The layout (goal, obstacle) of the episode; the object is where it is measured.
        farl_core::Env::reset(&mut self.env, seed, obs_out)?;
        let deadline = Instant::now() + self.reset_wait;
        let object = loop {
            match self.object() {
                Ok(p) => break p,
                Err(_) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(10))
                }
                Err(e) => return Err(e),
            }
        };
        self.env
            .place(scene_vector(hand), scene_vector(object), obs_out)
    }

    fn update(&mut self, hand: Vector3<f64>, obs_out: &mut [f32]) -> Result<StepResult> {
        let object = self.object()?;
        let obstacle = self.receiver.any("obstacle").map(scene_vector);
        self.env
            .observe(scene_vector(hand), scene_vector(object), obstacle, obs_out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn receiver() -> (PoseReceiver, UdpSocket) {
        let cfg = PerceptionConfig {
            listen: "127.0.0.1:0".into(),
            ..PerceptionConfig::default()
        };
        let r = PoseReceiver::bind(&cfg).unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        tx.connect(r.addr()).unwrap();
        (r, tx)
    }

    /// Sends `text` and drains it (loopback delivers at once; a short wait makes sure).
    fn send(r: &mut PoseReceiver, tx: &UdpSocket, text: &str) -> Result<()> {
        tx.send(text.as_bytes()).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        r.drain()
    }

    #[test]
    fn good_messages_are_kept_per_object_and_low_confidence_ones_dropped() {
        let (mut r, tx) = receiver();
        let lines = "{\"v\":1,\"t\":1.0,\"id\":\"object\",\"p\":[0.1,0.6,0.02]}\n\
                     {\"v\":1,\"t\":1.0,\"id\":\"obstacle\",\"p\":[0,0.8,0.05],\"q\":[1,0,0,0],\"c\":0.9}\n";
        send(&mut r, &tx, lines).unwrap();
        let now = Instant::now();
        let max = Duration::from_millis(500);
        assert_eq!(
            r.fresh("object", now, max).unwrap(),
            Vector3::new(0.1, 0.6, 0.02)
        );
        assert_eq!(r.any("obstacle"), Some(Vector3::new(0.0, 0.8, 0.05)));
        send(
            &mut r,
            &tx,
            r#"{"v":1,"t":2.0,"id":"object","p":[0.3,0.6,0.02],"c":0.2}"#,
        )
        .unwrap();
        assert_eq!(
            r.any("object"),
            Some(Vector3::new(0.1, 0.6, 0.02)),
            "dropped"
        );
    }

    #[test]
    fn bad_messages_are_errors_naming_what_is_wrong() {
        for (text, wanted) in [
            (
                r#"{"v":2,"t":1,"id":"object","p":[0,0,0]}"#,
                "message version 2",
            ),
            (
                r#"{"v":1,"t":1,"id":"cup","p":[0,0,0]}"#,
                "unknown id `cup`",
            ),
            (
                r#"{"v":1,"t":1,"id":"object","p":[0,0]}"#,
                "`p` must be 3 finite numbers",
            ),
            (
                r#"{"v":1,"t":1,"id":"object","p":[0,0,1e9]}"#,
                "within 10 m",
            ),
            (
                r#"{"v":1,"t":1,"id":"object","p":[0,0,0],"q":[2,0,0,0]}"#,
                "unit quaternion",
            ),
            (
                r#"{"v":1,"t":1,"id":"object","p":[0,0,0],"c":1.5}"#,
                "`c` must be in [0, 1]",
            ),
            (
                r#"{"v":1,"t":1,"id":"object","p":[0,0,0],"extra":1}"#,
                "not a pose message",
            ),
            ("garbage", "not a pose message"),
        ] {
            let (mut r, tx) = receiver();
            let err = send(&mut r, &tx, text).unwrap_err().to_string();
            assert!(err.contains(wanted), "{text}: {err}");
            assert!(err.contains("pose message from 127.0.0.1:"), "{err}");
            assert!(r.any("object").is_none());
        }
        let (mut r, tx) = receiver();
        send(&mut r, &tx, r#"{"v":1,"t":5,"id":"object","p":[0,0.5,0]}"#).unwrap();
        let err = send(&mut r, &tx, r#"{"v":1,"t":4,"id":"object","p":[0,0.5,0]}"#)
            .unwrap_err()
            .to_string();
        assert!(err.contains("`t` went back"), "{err}");
    }

    #[test]
    fn bad_options_are_refused_naming_them() {
        for (cfg, wanted) in [
            (
                PerceptionConfig {
                    min_confidence: f32::NAN,
                    ..Default::default()
                },
                "min_confidence",
            ),
            (
                PerceptionConfig {
                    min_confidence: 1.5,
                    ..Default::default()
                },
                "min_confidence",
            ),
            (
                PerceptionConfig {
                    max_age_ms: 0,
                    ..Default::default()
                },
                "max_age_ms",
            ),
            (
                PerceptionConfig {
                    reset_wait_ms: 0,
                    ..Default::default()
                },
                "reset_wait_ms",
            ),
        ] {
            let err = PerceivedScene::new("franka-fragile-push-wall", &cfg)
                .err()
                .unwrap()
                .to_string();
            assert!(err.contains(wanted), "{err}");
        }
    }

    #[test]
    fn a_pose_older_than_the_limit_or_never_received_is_stale() {
        let (mut r, tx) = receiver();
        let max = Duration::from_millis(100);
        let err = r
            .fresh("object", Instant::now(), max)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("`object` pose is stale: never received"),
            "{err}"
        );
        send(&mut r, &tx, r#"{"v":1,"t":1,"id":"object","p":[0,0.5,0]}"#).unwrap();
        assert!(r.fresh("object", Instant::now(), max).is_ok());
        let later = Instant::now() + Duration::from_millis(150);
        let err = r.fresh("object", later, max).unwrap_err().to_string();
        assert!(err.contains("older than the 100 ms allowed"), "{err}");
    }
}
