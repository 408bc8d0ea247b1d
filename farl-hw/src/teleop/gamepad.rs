//! The `gamepad` device: any gamepad gilrs knows (Xbox, PlayStation, most USB and Bluetooth
//! pads), read through the cargo feature `gamepad` (on Linux it needs libudev: Debian's
//! `libudev-dev`).
//!
//! | control | what it does |
//! |---|---|
//! | left bumper (held) | enable: the hand moves only while it is held (the dead-man switch) |
//! | left stick | hand x (right +) and y (up = away +) |
//! | right stick, vertical | hand z (up +) |
//! | right trigger | gripper (released open, pulled closed) |
//! | A / Cross (south) | mark success · B / Circle (east): failure |
//! | X / Square (west) | discard · Y / Triangle (north): reset |
//! | Select / Back | start recording (recovery demos) · Start: quit |
//!
//! Sticks have a dead zone of [`GamepadMapper::deadzone`]. A disconnected pad stops the hand
//! until it is back and the enable button is pressed again.

use farl_core::Result;

#[cfg(feature = "gamepad")]
use super::TeleopInput;
use super::{shape_axis, Mark, Teleop, TELEOP_AXES};

/// A gamepad axis the mapper reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PadAxis {
    /// Left stick, horizontal (right +).
    LeftX,
    /// Left stick, vertical (up +).
    LeftY,
    /// Right stick, vertical (up +).
    RightY,
    /// Right trigger, 0 released … 1 pulled.
    RightTrigger,
}

/// A gamepad button the mapper reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PadButton {
    /// Left bumper: the enable (dead-man) button.
    Enable,
    /// South face button.
    South,
    /// East face button.
    East,
    /// West face button.
    West,
    /// North face button.
    North,
    /// Select / Back.
    Select,
    /// Start.
    Start,
}

/// A gamepad event, as the mapper sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PadEvent {
    /// An axis moved to a value in `[-1, 1]` (triggers `[0, 1]`).
    Axis(PadAxis, f32),
    /// A button went down (`true`) or up.
    Button(PadButton, bool),
    /// The pad was connected.
    Connected,
    /// The pad was lost.
    Disconnected,
}

/// Gamepad events to [`TeleopInput`](super::TeleopInput) (see the module docs); pure, so it is tested on synthetic
/// events.
#[derive(Clone, Debug, PartialEq)]
pub struct GamepadMapper {
    /// Stick values within this of 0 are 0 (default 0.12: pads rest a few percent off centre).
    pub deadzone: f32,
    /// Fraction of the action scale at full deflection (default 1).
    pub gain: f32,
    axes: [f32; 4],
    enabled: bool,
    connected: bool,
}

impl Default for GamepadMapper {
    fn default() -> Self {
        Self {
            deadzone: 0.12,
            gain: 1.0,
            axes: [0.0; 4],
            enabled: false,
            connected: true,
        }
    }
}

impl GamepadMapper {
    /// One event; returns the mark it sets, if any (marks fire when a button goes down).
    pub fn event(&mut self, ev: PadEvent) -> Option<Mark> {
        match ev {
            PadEvent::Axis(axis, v) => {
                let i = match axis {
                    PadAxis::LeftX => 0,
                    PadAxis::LeftY => 1,
                    PadAxis::RightY => 2,
                    PadAxis::RightTrigger => 3,
                };
                self.axes[i] = if v.is_finite() {
                    v.clamp(-1.0, 1.0)
                } else {
                    0.0
                };
            }
            PadEvent::Button(PadButton::Enable, down) => self.enabled = down && self.connected,
            PadEvent::Button(button, true) => {
                return Some(match button {
                    PadButton::South => Mark::Success,
                    PadButton::East => Mark::Failure,
                    PadButton::West => Mark::Discard,
                    PadButton::North => Mark::Reset,
                    PadButton::Select => Mark::Record,
                    PadButton::Start => Mark::Quit,
                    PadButton::Enable => return None,
                })
            }
            PadEvent::Button(_, false) => {}
            PadEvent::Connected => self.connected = true,
            PadEvent::Disconnected => {
                // Lost: stop, and stay stopped until the enable button is pressed anew.
                self.connected = false;
                self.enabled = false;
                self.axes = [0.0; 4];
            }
        }
        None
    }

    /// Whether the hand may move: the pad is connected and the enable button held.
    pub fn live(&self) -> bool {
        self.connected && self.enabled
    }

    /// The action: the sticks through the dead zone while [`live`](Self::live), else zero; the
    /// gripper follows the trigger (−1 released … 1 pulled) either way.
    pub fn action(&self) -> [f32; TELEOP_AXES] {
        let mut a = [0.0; TELEOP_AXES];
        if self.live() {
            for (out, &v) in a.iter_mut().zip(&self.axes[..3]) {
                *out = shape_axis(v, self.deadzone, self.gain);
            }
        }
        a[3] = 2.0 * self.axes[3].clamp(0.0, 1.0) - 1.0;
        a
    }
}

/// Reads a gamepad through gilrs.
#[cfg(feature = "gamepad")]
pub struct Gamepad {
    gilrs: gilrs::Gilrs,
    mapper: GamepadMapper,
}

#[cfg(feature = "gamepad")]
impl Gamepad {
    fn convert(ev: gilrs::EventType) -> Option<PadEvent> {
        use gilrs::{Axis, Button, EventType};
        let button = |b: Button| {
            Some(match b {
                Button::LeftTrigger => PadButton::Enable,
                Button::South => PadButton::South,
                Button::East => PadButton::East,
                Button::West => PadButton::West,
                Button::North => PadButton::North,
                Button::Select => PadButton::Select,
                Button::Start => PadButton::Start,
                _ => return None,
            })
        };
        Some(match ev {
            EventType::AxisChanged(axis, v, _) => PadEvent::Axis(
                match axis {
                    Axis::LeftStickX => PadAxis::LeftX,
                    Axis::LeftStickY => PadAxis::LeftY,
                    Axis::RightStickY => PadAxis::RightY,
                    _ => return None,
                },
                v,
            ),
            EventType::ButtonChanged(Button::RightTrigger2, v, _) => {
                PadEvent::Axis(PadAxis::RightTrigger, v)
            }
            EventType::ButtonPressed(b, _) => PadEvent::Button(button(b)?, true),
            EventType::ButtonReleased(b, _) => PadEvent::Button(button(b)?, false),
            EventType::Connected => PadEvent::Connected,
            EventType::Disconnected => PadEvent::Disconnected,
            _ => return None,
        })
    }
}

#[cfg(feature = "gamepad")]
impl Teleop for Gamepad {
    fn name(&self) -> &str {
        "gamepad"
    }

    fn poll(&mut self, _obs: &[f32], _now: f64) -> Result<TeleopInput> {
        let mut mark = None;
        while let Some(ev) = self.gilrs.next_event() {
            if let Some(e) = Self::convert(ev.event) {
                mark = mark.or(self.mapper.event(e));
            }
        }
        Ok(TeleopInput {
            action: self.mapper.action(),
            mark,
            stale: !self.mapper.live(),
        })
    }
}

/// Opens the first gamepad gilrs finds.
#[cfg(feature = "gamepad")]
pub fn open() -> Result<Box<dyn Teleop>> {
    let gilrs = gilrs::Gilrs::new().map_err(|e| super::config_error(format!("gamepad: {e}")))?;
    if gilrs.gamepads().next().is_none() {
        return Err(super::config_error(
            "gamepad: no gamepad is connected".into(),
        ));
    }
    Ok(Box::new(Gamepad {
        gilrs,
        mapper: GamepadMapper::default(),
    }))
}

/// Without the `gamepad` feature there is no gamepad reader.
#[cfg(not(feature = "gamepad"))]
pub fn open() -> Result<Box<dyn Teleop>> {
    Err(super::config_error(
        "this farl was built without gamepad support: rebuild with `--features gamepad` \
         (on Linux it needs libudev, Debian's libudev-dev)"
            .into(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sticks_move_the_hand_only_while_enable_is_held() {
        let mut g = GamepadMapper::default();
        g.event(PadEvent::Axis(PadAxis::LeftX, 1.0));
        g.event(PadEvent::Axis(PadAxis::LeftY, -0.56));
        g.event(PadEvent::Axis(PadAxis::RightY, 0.05));
        assert_eq!(g.action()[..3], [0.0; 3], "the dead-man switch is not held");
        g.event(PadEvent::Button(PadButton::Enable, true));
        let a = g.action();
        assert!((a[0] - 1.0).abs() < 1e-6);
        assert!((a[1] + 0.5).abs() < 1e-6, "dead zone rescaled: {a:?}");
        assert_eq!(a[2], 0.0, "inside the dead zone");
        g.event(PadEvent::Button(PadButton::Enable, false));
        assert_eq!(g.action()[..3], [0.0; 3], "let go of enable: stop");
    }

    #[test]
    fn a_lost_pad_stops_the_hand_until_enable_is_pressed_again() {
        let mut g = GamepadMapper::default();
        g.event(PadEvent::Button(PadButton::Enable, true));
        g.event(PadEvent::Axis(PadAxis::LeftX, 0.9));
        assert!(g.action()[0] > 0.0);
        g.event(PadEvent::Disconnected);
        assert_eq!(g.action()[..3], [0.0; 3]);
        g.event(PadEvent::Connected);
        g.event(PadEvent::Axis(PadAxis::LeftX, 0.9));
        assert_eq!(g.action()[0], 0.0, "still not enabled after reconnecting");
        g.event(PadEvent::Button(PadButton::Enable, true));
        assert!(g.action()[0] > 0.0);
    }

    #[test]
    fn face_buttons_mark_on_press_and_the_trigger_is_the_gripper() {
        let mut g = GamepadMapper::default();
        for (b, m) in [
            (PadButton::South, Mark::Success),
            (PadButton::East, Mark::Failure),
            (PadButton::West, Mark::Discard),
            (PadButton::North, Mark::Reset),
            (PadButton::Select, Mark::Record),
            (PadButton::Start, Mark::Quit),
        ] {
            assert_eq!(g.event(PadEvent::Button(b, true)), Some(m));
            assert_eq!(g.event(PadEvent::Button(b, false)), None);
        }
        assert_eq!(g.action()[3], -1.0);
        g.event(PadEvent::Axis(PadAxis::RightTrigger, 1.0));
        assert_eq!(g.action()[3], 1.0);
        g.event(PadEvent::Axis(PadAxis::LeftX, f32::NAN));
        g.event(PadEvent::Button(PadButton::Enable, true));
        assert_eq!(g.action()[0], 0.0, "a NaN axis is no input");
    }
}
