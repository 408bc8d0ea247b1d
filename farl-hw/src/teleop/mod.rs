//! Teleoperation: a person (or a script) drives the hand to record demonstrations through any
//! [`farl_core::Env`], a [`RobotEnv`](crate::env::RobotEnv) on an arm included.
//!
//! A [`Teleop`] device is polled once per control period and answers with a [`TeleopInput`]: a
//! hand velocity in action units (each axis in `[-1, 1]`, the task's action scale; the env
//! multiplies by its speed) and, at most once per poll, a [`Mark`] the operator pressed
//! (success, failure, discard, reset, record, quit). [`recorder::record_demos`] turns the polls
//! into labelled episodes of a [`farl_core::Dataset`].
//!
//! Every device obeys the **dead-man rule**: no fresh input, or a lost device, means zero
//! velocity. The devices:
//!
//! | name | device | dead-man |
//! |---|---|---|
//! | `keyboard` | the terminal ([`keyboard`], crossterm) | a key moves the hand for [`KeyboardMapper::hold`] after its last press or repeat |
//! | `gamepad` | any gamepad ([`gamepad`], gilrs; cargo feature `gamepad`) | the enable button (left bumper) must be held |
//! | `spacemouse` | a 3Dconnexion SpaceMouse ([`spacemouse`], HID reports via hidapi; feature `spacemouse`) | no report for [`SpaceMouseMapper::timeout`] |
//! | `scripted` | a FailureBench scripted policy ([`scripted`]) | — (tests and dry runs) |
//!
//! Each real device is split in two: a mapper (pure: device events in, [`TeleopInput`] out,
//! unit-tested on synthetic events) and a thin shell that reads the device.

pub mod gamepad;
pub mod keyboard;
pub mod recorder;
pub mod scripted;
pub mod spacemouse;

pub use gamepad::{GamepadMapper, PadAxis, PadButton, PadEvent};
pub use keyboard::{Key, KeyPhase, Keyboard, KeyboardMapper};
pub use recorder::{record_demos, RecordConfig, RecordReport, RecordStatus};
pub use scripted::ScriptedTeleop;
pub use spacemouse::SpaceMouseMapper;

use farl_core::{DemoKind, Error, Result};

/// Axes a device writes: hand velocity x, y, z (task frame) and the gripper (−1 open … 1 closed;
/// tasks without a gripper ignore it).
pub const TELEOP_AXES: usize = 4;

/// Teleoperation devices [`build_teleop`] knows.
pub const DEVICES: &[&str] = &["keyboard", "gamepad", "spacemouse", "scripted"];

/// What the operator says about the episode being recorded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Mark {
    /// The episode is done and is kept as it is.
    Success,
    /// The hand just drove into a failure: the last step is labelled cost 1 and terminal, as in
    /// simulated failure demos, and the episode is kept.
    Failure,
    /// Drop the episode being recorded; the next starts from home.
    Discard,
    /// Drop the episode and have the scene put back (an intervention) before the next one.
    Reset,
    /// Start recording here (recovery demos: after driving into a near-failure state).
    Record,
    /// End the session; the episodes kept so far are saved.
    Quit,
}

impl Mark {
    /// The label's name in reports and recording metadata.
    pub fn as_str(self) -> &'static str {
        match self {
            Mark::Success => "success",
            Mark::Failure => "failure",
            Mark::Discard => "discard",
            Mark::Reset => "reset",
            Mark::Record => "record",
            Mark::Quit => "quit",
        }
    }
}

/// One control period's reading of a device.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TeleopInput {
    /// Hand velocity x, y, z and gripper, in action units (`[-1, 1]` each).
    pub action: [f32; TELEOP_AXES],
    /// A mark pressed since the last poll.
    pub mark: Option<Mark>,
    /// The device is not delivering input (lost, unplugged, timed out): `action` is zero.
    pub stale: bool,
}

/// A teleoperation device (see the module docs). Not `Send`: a device is read from the thread
/// that opened it (gilrs' and the terminal's handles are tied to it).
pub trait Teleop {
    /// The device's name (`keyboard`, `gamepad`, ...), recorded with the demos.
    fn name(&self) -> &str;
    /// Called before episode `episode` starts; `seed` is that episode's seed (the scripted
    /// device draws from it; people ignore it).
    fn begin_episode(&mut self, _episode: usize, _seed: u64) -> Result<()> {
        Ok(())
    }
    /// Reads the device once per control period: `obs` is the current observation (only the
    /// scripted device looks at it), `now` the session clock in seconds.
    fn poll(&mut self, obs: &[f32], now: f64) -> Result<TeleopInput>;
}

/// The dead-man rule's clock: when input was last seen (none until the first).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DeadMan {
    last: Option<f64>,
}

impl DeadMan {
    /// Input was seen at `now`.
    pub fn feed(&mut self, now: f64) {
        self.last = Some(now);
    }

    /// The device was lost: nothing counts until it is fed again.
    pub fn lose(&mut self) {
        self.last = None;
    }

    /// Whether input seen so far still counts at `now`: it is at most `timeout` seconds old.
    pub fn alive(&self, now: f64, timeout: f64) -> bool {
        self.last.is_some_and(|t| now - t <= timeout)
    }
}

/// One stick or key axis in action units: values within `deadzone` of 0 are 0, the rest rescaled
/// so the output still reaches ±1 at full deflection, then times `gain`, clipped to `[-1, 1]`.
pub fn shape_axis(value: f32, deadzone: f32, gain: f32) -> f32 {
    if !value.is_finite() {
        return 0.0;
    }
    let v = value.clamp(-1.0, 1.0);
    let magnitude = ((v.abs() - deadzone) / (1.0 - deadzone).max(f32::EPSILON)).max(0.0);
    (v.signum() * magnitude * gain).clamp(-1.0, 1.0)
}

fn config_error(message: String) -> Error {
    Error::Config {
        context: "teleop".into(),
        message,
    }
}

/// Refuses a device name that is not one of [`DEVICES`] (checkable before an arm is connected).
pub fn check_device(name: &str) -> Result<()> {
    match DEVICES.contains(&name) {
        true => Ok(()),
        false => Err(config_error(format!(
            "unknown teleop device `{name}`; known: {}",
            DEVICES.join(", ")
        ))),
    }
}

/// The device named `name` (one of [`DEVICES`]) for recording `kind` demos of FailureBench task
/// `task` (the scripted device replays that task's scripted policies; the others ignore it).
pub fn build_teleop(name: &str, task: &str, kind: DemoKind) -> Result<Box<dyn Teleop>> {
    check_device(name)?;
    match name {
        "keyboard" => Ok(Box::new(Keyboard::open()?)),
        "gamepad" => gamepad::open(),
        "spacemouse" => spacemouse::open(),
        // `scripted`: the only name left after the check.
        _ => Ok(Box::new(ScriptedTeleop::new(task, kind)?)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_dead_man_counts_input_only_while_it_is_fresh() {
        let mut d = DeadMan::default();
        assert!(!d.alive(0.0, 0.5), "no input yet");
        d.feed(1.0);
        assert!(d.alive(1.2, 0.5) && d.alive(1.5, 0.5));
        assert!(!d.alive(1.51, 0.5));
        d.feed(2.0);
        d.lose();
        assert!(!d.alive(2.0, 0.5), "a lost device is no input");
    }

    #[test]
    fn axes_have_a_deadzone_a_gain_and_stay_in_range() {
        assert_eq!(shape_axis(0.05, 0.1, 1.0), 0.0);
        assert_eq!(shape_axis(-0.1, 0.1, 1.0), 0.0);
        assert!((shape_axis(1.0, 0.1, 1.0) - 1.0).abs() < 1e-6);
        assert!((shape_axis(-0.55, 0.1, 1.0) + 0.5).abs() < 1e-6);
        assert!((shape_axis(1.0, 0.1, 0.5) - 0.5).abs() < 1e-6);
        assert_eq!(shape_axis(7.0, 0.0, 3.0), 1.0);
        assert_eq!(shape_axis(f32::NAN, 0.0, 1.0), 0.0);
    }

    #[test]
    fn unknown_devices_are_named() {
        let err = build_teleop("joystick", "bounded-push", DemoKind::Task)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("unknown teleop device `joystick`"), "{err}");
        assert!(
            err.contains("keyboard, gamepad, spacemouse, scripted"),
            "{err}"
        );
    }
}
