//! [`Operator`]: the person who puts the scene back after a failure. On a real robot a terminal
//! prompt; in tests and against the mock an automatic one. `RobotEnv` counts every call as an
//! intervention, the quantity FARL is meant to reduce.

use std::io::{BufRead, Write};

use farl_core::Result;

/// Resets the physical scene when an episode failed.
pub trait Operator: Send {
    /// Called before the next episode after a failure; returns once the scene is reset.
    /// `reason` says why: `constraint violated (<kind>)` with the failure's
    /// [`FailureKind`](farl_core::FailureKind) (`off_table`: the object is off the table), or
    /// the robot error that stopped the episode.
    fn reset_scene(&mut self, episode: usize, reason: &str) -> Result<()>;

    /// Called before every episode once the arm is home (after [`Operator::reset_scene`] when
    /// one was due), with the episode's seed: an operator that sets the scene up for every
    /// episode (the mock's, which puts its objects at the episode's layout) does it here. Not
    /// an intervention. The default does nothing: a person resets after failures, and after a
    /// success the scene stays as the arm left it.
    fn prepare_episode(&mut self, episode: usize, seed: u64) -> Result<()> {
        let _ = (episode, seed);
        Ok(())
    }
}

/// Resets nothing itself: for simulated scenes that the estimator re-places on reset.
#[derive(Clone, Copy, Debug, Default)]
pub struct AutoOperator;

impl Operator for AutoOperator {
    fn reset_scene(&mut self, _episode: usize, _reason: &str) -> Result<()> {
        Ok(())
    }
}

/// Asks a person on the terminal to reset the scene and waits for Enter.
#[derive(Clone, Copy, Debug, Default)]
pub struct TerminalOperator;

impl Operator for TerminalOperator {
    fn reset_scene(&mut self, episode: usize, reason: &str) -> Result<()> {
        let mut out = std::io::stderr();
        let io = |e| farl_core::Error::io("terminal", e);
        // A keyboard teleop holds the terminal in raw mode, where Enter never ends a line.
        let raw = crossterm::terminal::is_raw_mode_enabled().unwrap_or(false);
        if raw {
            crossterm::terminal::disable_raw_mode().map_err(io)?;
        }
        write!(
            out,
            "\nepisode {episode} failed ({reason}). Reset the scene, then press Enter: "
        )
        .map_err(io)?;
        out.flush().map_err(io)?;
        let mut line = String::new();
        std::io::stdin().lock().read_line(&mut line).map_err(io)?;
        if raw {
            crossterm::terminal::enable_raw_mode().map_err(io)?;
        }
        Ok(())
    }
}

/// Resets the objects of `farl robot mock-franka --scene`: asks the mock's scene for the
/// episode's layout over its control socket and waits for its answer (what a person does on a
/// real table, done by the mock).
#[derive(Debug)]
pub struct MockSceneOperator {
    socket: std::net::UdpSocket,
    scene: std::net::SocketAddr,
}

/// How long the `mock-scene` operator waits for the mock's answer.
const MOCK_SCENE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

impl MockSceneOperator {
    /// An operator for the mock scene taking requests at `scene` (`127.0.0.1:PORT`).
    pub fn new(scene: &str) -> Result<Self> {
        let bad = |message: String| farl_core::Error::Config {
            context: "operator `mock-scene`".into(),
            message,
        };
        let scene: std::net::SocketAddr = scene
            .parse()
            .map_err(|e| bad(format!("scene_control `{scene}`: {e}")))?;
        let io = |e| farl_core::Error::io("operator `mock-scene` socket", e);
        let socket = std::net::UdpSocket::bind((scene.ip(), 0)).map_err(io)?;
        socket
            .set_read_timeout(Some(MOCK_SCENE_TIMEOUT))
            .map_err(io)?;
        Ok(Self { socket, scene })
    }
}

impl Operator for MockSceneOperator {
    fn reset_scene(&mut self, episode: usize, _reason: &str) -> Result<()> {
        self.request(episode as u64)
    }

    fn prepare_episode(&mut self, _episode: usize, seed: u64) -> Result<()> {
        self.request(seed)
    }
}

impl MockSceneOperator {
    /// Asks the mock for layout `layout` and waits until it says the objects are there.
    fn request(&mut self, layout: u64) -> Result<()> {
        let episode = layout;
        let fail = |what: String| {
            farl_core::Error::Robot(farl_core::RobotError::Network(format!(
                "mock scene at {}: {what}",
                self.scene
            )))
        };
        let request = format!("{{\"v\":1,\"reset\":{episode}}}");
        self.socket
            .send_to(request.as_bytes(), self.scene)
            .map_err(|e| fail(format!("reset request not sent: {e}")))?;
        let mut buf = [0u8; 256];
        loop {
            let (n, from) = self
                .socket
                .recv_from(&mut buf)
                .map_err(|e| fail(format!("no answer to the reset request: {e}")))?;
            let answer: serde_json::Value = match serde_json::from_slice(&buf[..n]) {
                Ok(v) if from == self.scene => v,
                _ => continue,
            };
            if answer["reset"] == episode && answer["done"] == true {
                return Ok(());
            }
        }
    }
}
