//! The `spacemouse` device: a 3Dconnexion SpaceMouse (SpaceNavigator, SpaceMouse Compact /
//! Wireless / Pro) read as raw HID reports through the cargo feature `spacemouse` (hidapi; on
//! Linux the user needs read access to the device's `/dev/hidraw*`, e.g. a udev rule).
//!
//! The reports ([`SpaceMouseMapper::report`]): id 1 carries the translation x, y, z as
//! little-endian `i16` (newer devices append the rotation in the same report), id 2 the rotation
//! (ignored: the hand's orientation is held), id 3 the buttons as a bit mask (bit 0 left, bit 1
//! right). The cap's axes map to the hand as: x (right) → hand +x, y (pulled toward you) → hand
//! −y, z (pressed down) → hand −z, so pushing the cap away from you moves the hand away and
//! lifting it moves the hand up.
//!
//! | button | mark (on release) |
//! |---|---|
//! | left | success |
//! | right | failure |
//! | both together | discard |
//!
//! Dead-man rule: the device reports while the cap is displaced; no report for
//! [`SpaceMouseMapper::timeout`] seconds, or a read error, means zero velocity.

use farl_core::{Error, Result};

#[cfg(feature = "spacemouse")]
use super::TeleopInput;
use super::{shape_axis, DeadMan, Mark, Teleop, TELEOP_AXES};

/// SpaceMouse HID reports to [`TeleopInput`](super::TeleopInput) (see the module docs); pure, so it is tested on
/// synthetic reports.
#[derive(Clone, Debug, PartialEq)]
pub struct SpaceMouseMapper {
    /// Raw value of full deflection (default 350, the SpaceNavigator's range).
    pub full_scale: f32,
    /// Fraction of full scale read as 0 (default 0.1: the cap rests slightly off zero).
    pub deadzone: f32,
    /// Fraction of the action scale at full deflection (default 1).
    pub gain: f32,
    /// Seconds without a report after which the hand stops (default 0.25).
    pub timeout: f64,
    translation: [f32; 3],
    buttons: u8,
    chord: u8,
    dead_man: DeadMan,
}

impl Default for SpaceMouseMapper {
    fn default() -> Self {
        Self {
            full_scale: 350.0,
            deadzone: 0.1,
            gain: 1.0,
            timeout: 0.25,
            translation: [0.0; 3],
            buttons: 0,
            chord: 0,
            dead_man: DeadMan::default(),
        }
    }
}

fn report_error(message: String) -> Error {
    Error::Config {
        context: "SpaceMouse HID report".into(),
        message,
    }
}

impl SpaceMouseMapper {
    /// One HID report received at `now`; returns the mark it completes, if any. A translation or
    /// button report too short for its id is an error naming it; reports of other ids are
    /// ignored.
    pub fn report(&mut self, bytes: &[u8], now: f64) -> Result<Option<Mark>> {
        let need = |n: usize| {
            if bytes.len() < n {
                Err(report_error(format!(
                    "report id {} has {} bytes, needs {n}",
                    bytes[0],
                    bytes.len()
                )))
            } else {
                Ok(())
            }
        };
        match bytes.first() {
            None => Err(report_error("an empty report".into())),
            Some(1) => {
                need(7)?;
                let raw = |i: usize| i16::from_le_bytes([bytes[i], bytes[i + 1]]) as f32;
                self.translation = [raw(1), -raw(3), -raw(5)];
                self.dead_man.feed(now);
                Ok(None)
            }
            Some(2) => {
                self.dead_man.feed(now);
                Ok(None)
            }
            Some(3) => {
                need(2)?;
                Ok(self.buttons(bytes[1] & 0b11))
            }
            Some(_) => Ok(None),
        }
    }

    /// New button state: the buttons pressed since all were up form a chord, marked when the
    /// last is released.
    fn buttons(&mut self, now_down: u8) -> Option<Mark> {
        self.chord |= now_down;
        self.buttons = now_down;
        if now_down != 0 {
            return None;
        }
        let mark = match std::mem::take(&mut self.chord) {
            0b01 => Mark::Success,
            0b10 => Mark::Failure,
            0b11 => Mark::Discard,
            _ => return None,
        };
        Some(mark)
    }

    /// The device was lost or a read failed: stop until reports come again.
    pub fn lose(&mut self) {
        self.dead_man.lose();
        self.translation = [0.0; 3];
    }

    /// Whether the last report still counts at `now`.
    pub fn live(&self, now: f64) -> bool {
        self.dead_man.alive(now, self.timeout)
    }

    /// The action at `now`: the cap's deflection through the dead zone while reports are fresh,
    /// else zero; no gripper (0).
    pub fn action(&self, now: f64) -> [f32; TELEOP_AXES] {
        let mut a = [0.0; TELEOP_AXES];
        if self.live(now) {
            for (out, &v) in a.iter_mut().zip(&self.translation) {
                *out = shape_axis(v / self.full_scale, self.deadzone, self.gain);
            }
        }
        a
    }
}

/// Reads a SpaceMouse through hidapi.
#[cfg(feature = "spacemouse")]
pub struct SpaceMouse {
    device: hidapi::HidDevice,
    mapper: SpaceMouseMapper,
}

/// USB vendor ids of SpaceMouse devices: 3Dconnexion, and Logitech for the older ones.
#[cfg(feature = "spacemouse")]
const VENDORS: [u16; 2] = [0x256f, 0x046d];

/// Logitech-era SpaceMouse product ids (3Dconnexion's own vendor id is all SpaceMice).
#[cfg(feature = "spacemouse")]
const LOGITECH_PRODUCTS: [u16; 6] = [0xc623, 0xc625, 0xc626, 0xc627, 0xc628, 0xc62b];

#[cfg(feature = "spacemouse")]
impl Teleop for SpaceMouse {
    fn name(&self) -> &str {
        "spacemouse"
    }

    fn poll(&mut self, _obs: &[f32], now: f64) -> Result<TeleopInput> {
        let mut buf = [0u8; 64];
        let mut mark = None;
        loop {
            match self.device.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => mark = mark.or(self.mapper.report(&buf[..n], now)?),
                Err(_) => {
                    // Unplugged or unreadable: the dead-man rule stops the hand.
                    self.mapper.lose();
                    break;
                }
            }
        }
        Ok(TeleopInput {
            action: self.mapper.action(now),
            mark,
            stale: !self.mapper.live(now),
        })
    }
}

/// Opens the first SpaceMouse hidapi lists.
#[cfg(feature = "spacemouse")]
pub fn open() -> Result<Box<dyn Teleop>> {
    let fail = |m: String| super::config_error(format!("spacemouse: {m}"));
    let api = hidapi::HidApi::new().map_err(|e| fail(e.to_string()))?;
    let info = api
        .device_list()
        .find(|d| {
            d.vendor_id() == VENDORS[0]
                || (d.vendor_id() == VENDORS[1] && LOGITECH_PRODUCTS.contains(&d.product_id()))
        })
        .ok_or_else(|| fail("no SpaceMouse found (is /dev/hidraw* readable?)".into()))?;
    let device = info.open_device(&api).map_err(|e| fail(e.to_string()))?;
    device
        .set_blocking_mode(false)
        .map_err(|e| fail(e.to_string()))?;
    Ok(Box::new(SpaceMouse {
        device,
        mapper: SpaceMouseMapper::default(),
    }))
}

/// Without the `spacemouse` feature there is no SpaceMouse reader.
#[cfg(not(feature = "spacemouse"))]
pub fn open() -> Result<Box<dyn Teleop>> {
    Err(super::config_error(
        "this farl was built without SpaceMouse support: rebuild with `--features spacemouse`"
            .into(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn translation(x: i16, y: i16, z: i16) -> Vec<u8> {
        let mut r = vec![1u8];
        for v in [x, y, z] {
            r.extend_from_slice(&v.to_le_bytes());
        }
        r
    }

    #[test]
    fn the_cap_maps_to_the_hand_through_the_dead_zone() {
        let mut m = SpaceMouseMapper::default();
        m.report(&translation(350, -175, 20), 0.0).unwrap();
        let a = m.action(0.1);
        assert!((a[0] - 1.0).abs() < 1e-6, "{a:?}");
        // y pulled toward you is −y; −175 raw is 0.5 of full scale → (0.5 − 0.1) / 0.9.
        assert!((a[1] - 0.4 / 0.9).abs() < 1e-5, "{a:?}");
        assert_eq!(a[2], 0.0, "inside the dead zone");
        // A newer device's 13-byte report (rotation appended) reads the same.
        let mut long = translation(0, 0, -350);
        long.extend_from_slice(&[9; 6]);
        m.report(&long, 0.2).unwrap();
        assert!((m.action(0.2)[2] - 1.0).abs() < 1e-6, "lifting is up");
    }

    #[test]
    fn no_report_for_the_timeout_or_a_lost_device_stops_the_hand() {
        let mut m = SpaceMouseMapper::default();
        assert_eq!(m.action(0.0), [0.0; 4], "no report yet");
        m.report(&translation(300, 0, 0), 1.0).unwrap();
        assert!(m.action(1.25)[0] > 0.0);
        assert_eq!(m.action(1.26)[0], 0.0, "the dead-man rule");
        m.report(&[2, 0, 0, 0, 0, 0, 0], 2.0).unwrap();
        assert!(m.action(2.0)[0] > 0.0, "a rotation report is input too");
        m.lose();
        assert_eq!(m.action(2.0), [0.0; 4]);
    }

    #[test]
    fn buttons_mark_on_release_and_both_discard() {
        let mut m = SpaceMouseMapper::default();
        assert_eq!(m.report(&[3, 0b01], 0.0).unwrap(), None, "pressed");
        assert_eq!(m.report(&[3, 0], 0.1).unwrap(), Some(Mark::Success));
        assert_eq!(m.report(&[3, 0b10], 0.2).unwrap(), None);
        assert_eq!(m.report(&[3, 0], 0.3).unwrap(), Some(Mark::Failure));
        // A chord: left, then both, then right released first, then left.
        m.report(&[3, 0b01], 0.4).unwrap();
        m.report(&[3, 0b11], 0.5).unwrap();
        assert_eq!(m.report(&[3, 0b01], 0.6).unwrap(), None);
        assert_eq!(m.report(&[3, 0], 0.7).unwrap(), Some(Mark::Discard));
    }

    #[test]
    fn short_reports_are_errors_and_unknown_ids_are_ignored() {
        let mut m = SpaceMouseMapper::default();
        let err = m.report(&[1, 0, 0], 0.0).unwrap_err().to_string();
        assert!(err.contains("report id 1 has 3 bytes, needs 7"), "{err}");
        assert!(m.report(&[], 0.0).is_err());
        assert!(m.report(&[3], 0.0).is_err());
        assert_eq!(m.report(&[23, 1, 2], 0.0).unwrap(), None);
        assert_eq!(m.action(0.0), [0.0; 4], "none of them was input");
    }
}
