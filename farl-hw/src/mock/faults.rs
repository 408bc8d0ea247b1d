//! Fault-injection knobs of the mock Franka. Tick numbers count robot cycles since
//! the current motion started (tick 0 = the first state in Move mode); random faults apply only
//! while a motion runs, so handshakes and idle periods stay clean and tests stay deterministic.

use serde::{Deserialize, Serialize};

use crate::franka::protocol::{ControllerModeState, MoveStatus, PROTOCOL_VERSION};

/// `len` consecutive packets lost starting at motion tick `at`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Burst {
    /// First motion tick of the burst.
    pub at: u64,
    /// Number of consecutive packets lost.
    pub len: u64,
}

impl std::str::FromStr for Burst {
    type Err = String;
    /// Parses `AT:LEN`.
    fn from_str(s: &str) -> Result<Self, String> {
        let (at, len) = s
            .split_once(':')
            .ok_or_else(|| format!("burst `{s}` is not AT:LEN"))?;
        Ok(Burst {
            at: at
                .trim()
                .parse()
                .map_err(|e| format!("burst tick `{at}`: {e}"))?,
            len: len
                .trim()
                .parse()
                .map_err(|e| format!("burst length `{len}`: {e}"))?,
        })
    }
}

/// A tick of one motion: the `motion`-th Move the mock started (0 = the first of its life) and
/// its `tick`-th cycle.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MotionTick {
    /// Which motion.
    pub motion: u64,
    /// Its cycle.
    pub tick: u64,
}

impl std::str::FromStr for MotionTick {
    type Err = String;
    /// Parses `MOTION:TICK`.
    fn from_str(s: &str) -> Result<Self, String> {
        let (motion, tick) = s
            .split_once(':')
            .ok_or_else(|| format!("`{s}` is not MOTION:TICK"))?;
        Ok(MotionTick {
            motion: motion
                .trim()
                .parse()
                .map_err(|e| format!("motion `{motion}`: {e}"))?,
            tick: tick
                .trim()
                .parse()
                .map_err(|e| format!("tick `{tick}`: {e}"))?,
        })
    }
}

/// Every fault the mock can inject. `Default` is a perfect robot.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Faults {
    /// Probability that a state datagram is not sent.
    pub state_drop_prob: f64,
    /// Probability that a received command is discarded as if lost.
    pub command_drop_prob: f64,
    /// Explicit bursts of dropped states.
    pub state_bursts: Vec<Burst>,
    /// Explicit bursts of discarded commands.
    pub command_bursts: Vec<Burst>,
    /// Probability per motion tick that a random burst of discarded commands starts.
    pub random_burst_prob: f64,
    /// Length of random bursts.
    pub random_burst_len: u64,
    /// Delay before each state is sent, µs.
    pub delay_us: u64,
    /// Probability that a state is held back and sent after the next one.
    pub reorder_prob: f64,
    /// Probability that a state is sent twice.
    pub duplicate_prob: f64,
    /// Stop sending states from this motion tick on (the server stays connected).
    pub stop_stream_at: Option<u64>,
    /// At this motion tick send a datagram of this many bytes instead of the state.
    pub malformed_state_at: Option<(u64, usize)>,
    /// Close the TCP connection at this motion tick.
    pub tcp_close_at: Option<u64>,
    /// Force a Cartesian reflex at this motion tick (of every motion).
    pub reflex_at: Option<u64>,
    /// Force a Cartesian reflex at each of these ticks of one motion (once each: a client that
    /// recovers and starts a new motion gets on).
    pub reflexes: Vec<MotionTick>,
    /// Press the user stop at this motion tick.
    pub user_stop_at: Option<u64>,
    /// Answer every Move with this status instead of starting it.
    pub reject_move: Option<MoveStatus>,
    /// Report this controller mode during motions instead of the one the Move asked for (a
    /// controller that ignores the request).
    pub report_controller: Option<ControllerModeState>,
    /// Protocol version the server speaks.
    pub version: u16,
}

/// The largest UDP payload over IPv4.
pub const MAX_DATAGRAM: usize = 65_507;

impl Default for Faults {
    fn default() -> Self {
        Self {
            state_drop_prob: 0.0,
            command_drop_prob: 0.0,
            state_bursts: Vec::new(),
            command_bursts: Vec::new(),
            random_burst_prob: 0.0,
            random_burst_len: 0,
            delay_us: 0,
            reorder_prob: 0.0,
            duplicate_prob: 0.0,
            stop_stream_at: None,
            malformed_state_at: None,
            tcp_close_at: None,
            reflex_at: None,
            reflexes: Vec::new(),
            user_stop_at: None,
            reject_move: None,
            report_controller: None,
            version: PROTOCOL_VERSION,
        }
    }
}

impl Faults {
    /// Checks probabilities are in [0, 1].
    pub fn validate(&self) -> Result<(), String> {
        for (name, p) in [
            ("state_drop_prob", self.state_drop_prob),
            ("command_drop_prob", self.command_drop_prob),
            ("random_burst_prob", self.random_burst_prob),
            ("reorder_prob", self.reorder_prob),
            ("duplicate_prob", self.duplicate_prob),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!(
                    "fault `{name}` must be a probability in [0, 1], got {p}"
                ));
            }
        }
        if let Some((_, len)) = self.malformed_state_at {
            if !(1..=MAX_DATAGRAM).contains(&len) {
                return Err(format!(
                    "fault `malformed_state_at` sends 1..={MAX_DATAGRAM} bytes (a UDP datagram), got {len}"
                ));
            }
        }
        Ok(())
    }

    pub(crate) fn in_burst(bursts: &[Burst], tick: u64) -> bool {
        bursts.iter().any(|b| tick >= b.at && tick - b.at < b.len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn motion_ticks_parse_and_bad_ones_say_why() {
        let t: MotionTick = "2:150".parse().unwrap();
        assert_eq!(
            t,
            MotionTick {
                motion: 2,
                tick: 150
            }
        );
        for (text, wanted) in [
            ("2", "not MOTION:TICK"),
            ("a:1", "motion `a`"),
            ("1:-5", "tick `-5`"),
        ] {
            let err = text.parse::<MotionTick>().unwrap_err();
            assert!(err.contains(wanted), "{text}: {err}");
        }
    }
}
