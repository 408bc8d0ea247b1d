//! The `keyboard` device: the terminal in raw mode (crossterm).
//!
//! | keys | what they do |
//! |---|---|
//! | `d` / `a`, → / ← | hand +x / −x |
//! | `w` / `s`, ↑ / ↓ | hand +y / −y |
//! | `r` / `f`, PageUp / PageDown | hand +z / −z |
//! | `g` | toggle the gripper (open ↔ closed) |
//! | `+` / `-` | speed up / down by 0.1 (0.1–1, default 0.5 of the task's action scale) |
//! | Enter | mark success · `x`: failure · Backspace: discard · `h`/Home: reset |
//! | Space | start recording (recovery demos) |
//! | `q`, Esc, Ctrl-C | quit (the episodes kept so far are saved) |
//!
//! A terminal reports key presses and auto-repeats but, on most terminals, no release, so a key
//! moves the hand for [`KeyboardMapper::hold`] seconds after its last press or repeat and then
//! stops: holding a key keeps the hand moving (auto-repeat refreshes it), letting go stops it
//! within `hold`. That is the keyboard's dead-man rule. Where the terminal does report releases
//! (the kitty keyboard protocol), a release stops that axis at once.

use std::time::Duration;

use farl_core::{Error, Result};

use super::{Mark, Teleop, TeleopInput, TELEOP_AXES};

/// A key, as the mapper sees it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Key {
    /// A printable character (lower-cased by the shell).
    Char(char),
    /// ↑.
    Up,
    /// ↓.
    Down,
    /// ←.
    Left,
    /// →.
    Right,
    /// Page Up.
    PageUp,
    /// Page Down.
    PageDown,
    /// Home.
    Home,
    /// Enter.
    Enter,
    /// Backspace.
    Backspace,
    /// Escape.
    Esc,
    /// Ctrl-C (raw mode turns the interrupt into a key).
    Interrupt,
}

/// How a key event happened.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KeyPhase {
    /// Pressed.
    Press,
    /// Auto-repeated while held.
    Repeat,
    /// Released (only terminals with the kitty keyboard protocol report it).
    Release,
}

/// Keys to [`TeleopInput`] (see the module docs); pure, so it is tested on synthetic events.
#[derive(Clone, Debug, PartialEq)]
pub struct KeyboardMapper {
    /// Seconds a key keeps moving the hand after its last press or repeat (default 0.6: longer
    /// than the usual 0.25–0.5 s auto-repeat delay, so a held key moves the hand smoothly).
    pub hold: f64,
    /// Fraction of the action scale a key moves the hand at (default 0.5; `+`/`-` change it).
    pub gain: f32,
    /// Per axis: the sign of the held key and until when it counts.
    axes: [(f32, f64); 3],
    gripper: f32,
}

impl Default for KeyboardMapper {
    fn default() -> Self {
        Self {
            hold: 0.6,
            gain: 0.5,
            axes: [(0.0, f64::NEG_INFINITY); 3],
            gripper: -1.0,
        }
    }
}

/// The hand axis and direction a key drives, if it drives one.
fn axis_of(key: Key) -> Option<(usize, f32)> {
    Some(match key {
        Key::Char('d') | Key::Right => (0, 1.0),
        Key::Char('a') | Key::Left => (0, -1.0),
        Key::Char('w') | Key::Up => (1, 1.0),
        Key::Char('s') | Key::Down => (1, -1.0),
        Key::Char('r') | Key::PageUp => (2, 1.0),
        Key::Char('f') | Key::PageDown => (2, -1.0),
        _ => return None,
    })
}

/// The mark a key sets, if it sets one.
fn mark_of(key: Key) -> Option<Mark> {
    Some(match key {
        Key::Enter => Mark::Success,
        Key::Char('x') => Mark::Failure,
        Key::Backspace => Mark::Discard,
        Key::Char('h') | Key::Home => Mark::Reset,
        Key::Char(' ') => Mark::Record,
        Key::Char('q') | Key::Esc | Key::Interrupt => Mark::Quit,
        _ => return None,
    })
}

impl KeyboardMapper {
    /// One key event at time `now` (seconds); returns the mark it sets, if any.
    pub fn key(&mut self, key: Key, phase: KeyPhase, now: f64) -> Option<Mark> {
        if let Some((axis, sign)) = axis_of(key) {
            match phase {
                KeyPhase::Press | KeyPhase::Repeat => self.axes[axis] = (sign, now + self.hold),
                KeyPhase::Release if self.axes[axis].0 == sign => {
                    self.axes[axis] = (0.0, f64::NEG_INFINITY)
                }
                KeyPhase::Release => {}
            }
            return None;
        }
        if phase != KeyPhase::Press {
            return None;
        }
        match key {
            Key::Char('g') => self.gripper = -self.gripper,
            Key::Char('+') | Key::Char('=') => self.gain = (self.gain + 0.1).min(1.0),
            Key::Char('-') => self.gain = (self.gain - 0.1).max(0.1),
            _ => return mark_of(key),
        }
        None
    }

    /// The action at time `now`: each axis whose key is still held (within `hold`) at ±`gain`.
    pub fn action(&self, now: f64) -> [f32; TELEOP_AXES] {
        let mut a = [0.0; TELEOP_AXES];
        for (out, &(sign, until)) in a.iter_mut().zip(&self.axes) {
            if now <= until {
                *out = sign * self.gain;
            }
        }
        a[3] = self.gripper;
        a
    }

    /// Whether no key holds an axis at `now`.
    pub fn idle(&self, now: f64) -> bool {
        self.axes.iter().all(|&(_, until)| now > until)
    }
}

/// The terminal as a device: raw mode while it lives (restored on drop, also on a panic's
/// unwind), events read without blocking at each poll.
pub struct Keyboard {
    mapper: KeyboardMapper,
    releases: bool,
}

fn terminal_error(e: std::io::Error) -> Error {
    Error::io("terminal (keyboard teleop)", e)
}

impl Keyboard {
    /// Puts the terminal in raw mode (asking for key releases where the terminal offers them).
    pub fn open() -> Result<Self> {
        use crossterm::event::{KeyboardEnhancementFlags, PushKeyboardEnhancementFlags};
        crossterm::terminal::enable_raw_mode().map_err(terminal_error)?;
        let releases = crossterm::terminal::supports_keyboard_enhancement().unwrap_or(false);
        if releases {
            crossterm::execute!(
                std::io::stderr(),
                PushKeyboardEnhancementFlags(KeyboardEnhancementFlags::REPORT_EVENT_TYPES)
            )
            .map_err(terminal_error)?;
        }
        Ok(Self {
            mapper: KeyboardMapper::default(),
            releases,
        })
    }

    fn convert(ev: crossterm::event::KeyEvent) -> Option<(Key, KeyPhase)> {
        use crossterm::event::{KeyCode, KeyEventKind, KeyModifiers};
        let key = match ev.code {
            KeyCode::Char('c') if ev.modifiers.contains(KeyModifiers::CONTROL) => Key::Interrupt,
            KeyCode::Char(c) => Key::Char(c.to_ascii_lowercase()),
            KeyCode::Up => Key::Up,
            KeyCode::Down => Key::Down,
            KeyCode::Left => Key::Left,
            KeyCode::Right => Key::Right,
            KeyCode::PageUp => Key::PageUp,
            KeyCode::PageDown => Key::PageDown,
            KeyCode::Home => Key::Home,
            KeyCode::Enter => Key::Enter,
            KeyCode::Backspace => Key::Backspace,
            KeyCode::Esc => Key::Esc,
            _ => return None,
        };
        let phase = match ev.kind {
            KeyEventKind::Press => KeyPhase::Press,
            KeyEventKind::Repeat => KeyPhase::Repeat,
            KeyEventKind::Release => KeyPhase::Release,
        };
        Some((key, phase))
    }
}

impl Drop for Keyboard {
    fn drop(&mut self) {
        if self.releases {
            let _ = crossterm::execute!(
                std::io::stderr(),
                crossterm::event::PopKeyboardEnhancementFlags
            );
        }
        let _ = crossterm::terminal::disable_raw_mode();
    }
}

impl Teleop for Keyboard {
    fn name(&self) -> &str {
        "keyboard"
    }

    fn poll(&mut self, _obs: &[f32], now: f64) -> Result<TeleopInput> {
        use crossterm::event::{poll, read, Event};
        let mut mark = None;
        while poll(Duration::ZERO).map_err(terminal_error)? {
            if let Event::Key(ev) = read().map_err(terminal_error)? {
                if let Some((key, phase)) = Self::convert(ev) {
                    // The first mark of the period wins; later ones wait for the next poll.
                    let m = self.mapper.key(key, phase, now);
                    mark = mark.or(m);
                }
            }
        }
        Ok(TeleopInput {
            action: self.mapper.action(now),
            mark,
            stale: self.mapper.idle(now),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_key_moves_the_hand_and_letting_go_stops_it_within_the_hold() {
        let mut k = KeyboardMapper::default();
        assert_eq!(k.action(0.0)[..3], [0.0; 3], "nothing pressed");
        assert_eq!(k.key(Key::Char('w'), KeyPhase::Press, 1.0), None);
        assert_eq!(k.action(1.1)[..3], [0.0, 0.5, 0.0]);
        // Auto-repeat keeps it going past the first hold.
        k.key(Key::Char('w'), KeyPhase::Repeat, 1.5);
        assert_eq!(k.action(2.0)[1], 0.5);
        // Let go (no more repeats): stopped once the hold has run out.
        assert_eq!(k.action(2.11)[1], 0.0, "the dead-man rule");
        assert!(k.idle(2.11));
    }

    #[test]
    fn each_axis_and_direction_has_its_keys() {
        let mut k = KeyboardMapper::default();
        for (key, want) in [
            (Key::Right, [0.5, 0.0, 0.0]),
            (Key::Char('a'), [-0.5, 0.0, 0.0]),
            (Key::Down, [0.0, -0.5, 0.0]),
            (Key::PageUp, [0.0, 0.0, 0.5]),
            (Key::Char('f'), [0.0, 0.0, -0.5]),
        ] {
            let mut k2 = k.clone();
            k2.key(key, KeyPhase::Press, 0.0);
            assert_eq!(k2.action(0.1)[..3], want, "{key:?}");
        }
        // Two axes at once; a release (kitty protocol) stops its axis at once.
        k.key(Key::Char('d'), KeyPhase::Press, 0.0);
        k.key(Key::Char('r'), KeyPhase::Press, 0.0);
        assert_eq!(k.action(0.1)[..3], [0.5, 0.0, 0.5]);
        k.key(Key::Char('d'), KeyPhase::Release, 0.2);
        assert_eq!(k.action(0.2)[..3], [0.0, 0.0, 0.5]);
        // The opposite key's release leaves the axis alone.
        k.key(Key::Char('f'), KeyPhase::Release, 0.2);
        assert_eq!(k.action(0.2)[2], 0.5);
    }

    #[test]
    fn marks_gain_and_gripper() {
        let mut k = KeyboardMapper::default();
        for (key, mark) in [
            (Key::Enter, Mark::Success),
            (Key::Char('x'), Mark::Failure),
            (Key::Backspace, Mark::Discard),
            (Key::Home, Mark::Reset),
            (Key::Char(' '), Mark::Record),
            (Key::Esc, Mark::Quit),
            (Key::Interrupt, Mark::Quit),
        ] {
            assert_eq!(k.key(key, KeyPhase::Press, 0.0), Some(mark), "{key:?}");
            assert_eq!(
                k.key(key, KeyPhase::Repeat, 0.0),
                None,
                "a held key marks once"
            );
        }
        for _ in 0..10 {
            k.key(Key::Char('+'), KeyPhase::Press, 0.0);
        }
        k.key(Key::Char('s'), KeyPhase::Press, 0.0);
        assert_eq!(k.action(0.0)[1], -1.0, "gain tops out at 1");
        for _ in 0..20 {
            k.key(Key::Char('-'), KeyPhase::Press, 0.0);
        }
        assert!((k.action(0.0)[1] + 0.1).abs() < 1e-6, "and bottoms at 0.1");
        assert_eq!(k.action(0.0)[3], -1.0, "the gripper starts open");
        k.key(Key::Char('g'), KeyPhase::Press, 0.0);
        assert_eq!(k.action(0.0)[3], 1.0);
    }
}
