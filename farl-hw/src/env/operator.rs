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
