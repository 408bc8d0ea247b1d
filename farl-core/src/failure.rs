//! [`FailureKind`]: which rule a failure step broke (a task's own constraint, the object leaving
//! the table, a robot's stop...), carried by [`StepResult`](crate::StepResult) next to its cost.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// The name of a kind of failure: 1 to [`FailureKind::MAX_LEN`] characters of `a`–`z`, `0`–`9`
/// and `_`, starting with a letter (`boundary`, `wall_contact`, `off_table`).
///
/// A small `Copy` value (no allocation on the step path) that serialises as its name, so an env
/// of any crate (a simulated task, a robot) can name its own kinds and every record of them
/// (`episodes.csv`, `metrics.mcap`, bench run files) reads the same. [`FailureKind::CONSTRAINT`]
/// is the kind of a failure whose env names none; [`FailureKind::OFF_TABLE`] is FailureBench's
/// object-left-the-table failure, which every task has.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct FailureKind {
    len: u8,
    bytes: [u8; FailureKind::MAX_LEN],
}

/// A name that [`FailureKind::new`] refuses.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("invalid failure kind `{name}`: {reason}")]
pub struct InvalidFailureKind {
    /// The name given.
    pub name: String,
    /// What is wrong with it.
    pub reason: &'static str,
}

impl FailureKind {
    /// The longest name a kind may have.
    pub const MAX_LEN: usize = 23;

    /// The generic kind: a failure of the env's own constraint when the env names no kind.
    pub const CONSTRAINT: FailureKind = FailureKind::from_static("constraint");

    /// The object left the table (or dropped below its top): someone has to fetch it.
    pub const OFF_TABLE: FailureKind = FailureKind::from_static("off_table");

    /// The kind named `name`, or why the name is not one.
    pub fn new(name: &str) -> Result<Self, InvalidFailureKind> {
        Self::parse(name).map_err(|reason| InvalidFailureKind {
            name: name.to_string(),
            reason,
        })
    }

    /// The kind named by a constant, for `const` items (`const WALL: FailureKind =
    /// FailureKind::from_static("wall_contact");`), where an invalid name fails the build.
    ///
    /// # Panics
    ///
    /// When `name` is not a valid kind name (see [`FailureKind::new`]); in a `const` item that
    /// is a compile-time error, never a run-time one.
    pub const fn from_static(name: &'static str) -> Self {
        match Self::parse(name) {
            Ok(k) => k,
            Err(reason) => panic!("{}", reason),
        }
    }

    const fn parse(name: &str) -> Result<Self, &'static str> {
        let b = name.as_bytes();
        if b.is_empty() {
            return Err("a failure kind needs a name");
        }
        if b.len() > Self::MAX_LEN {
            return Err("a failure kind has at most 23 characters");
        }
        if !b[0].is_ascii_lowercase() {
            return Err("a failure kind starts with a letter a-z");
        }
        let mut bytes = [0u8; Self::MAX_LEN];
        let mut i = 0;
        while i < b.len() {
            let c = b[i];
            if !(c.is_ascii_lowercase() || c.is_ascii_digit() || c == b'_') {
                return Err("a failure kind holds only a-z, 0-9 and _");
            }
            bytes[i] = c;
            i += 1;
        }
        Ok(Self {
            len: b.len() as u8,
            bytes,
        })
    }

    /// The name.
    pub fn as_str(&self) -> &str {
        // Only ASCII is ever stored (checked by `parse`), so this cannot fail; the fallback keeps
        // the function total anyway.
        std::str::from_utf8(&self.bytes[..self.len as usize]).unwrap_or("constraint")
    }
}

impl Default for FailureKind {
    /// [`FailureKind::CONSTRAINT`].
    fn default() -> Self {
        Self::CONSTRAINT
    }
}

impl fmt::Display for FailureKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl fmt::Debug for FailureKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_tuple("FailureKind").field(&self.as_str()).finish()
    }
}

impl FromStr for FailureKind {
    type Err = InvalidFailureKind;
    fn from_str(s: &str) -> Result<Self, InvalidFailureKind> {
        Self::new(s)
    }
}

impl Serialize for FailureKind {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl<'de> Deserialize<'de> for FailureKind {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = std::borrow::Cow::<'de, str>::deserialize(d)?;
        Self::new(&name).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_bad_names_are_refused() {
        let k = FailureKind::new("wall_contact").unwrap();
        assert_eq!(k.as_str(), "wall_contact");
        assert_eq!(k.to_string(), "wall_contact");
        assert_eq!(format!("{k:?}"), "FailureKind(\"wall_contact\")");
        assert_eq!(FailureKind::OFF_TABLE.as_str(), "off_table");
        assert_eq!(FailureKind::default(), FailureKind::CONSTRAINT);
        let json = serde_json::to_string(&Some(k)).unwrap();
        assert_eq!(json, "\"wall_contact\"");
        let back: Option<FailureKind> = serde_json::from_str(&json).unwrap();
        assert_eq!(back, Some(k));
        let longest = "a".repeat(FailureKind::MAX_LEN);
        assert_eq!(FailureKind::new(&longest).unwrap().as_str(), longest);
        for bad in ["", "Boundary", "1st", "off-table", "é", &"a".repeat(24)] {
            let err = FailureKind::new(bad).unwrap_err();
            assert!(err.to_string().contains("invalid failure kind"), "{err}");
            assert!(serde_json::from_str::<FailureKind>(&format!("\"{bad}\"")).is_err());
        }
    }
}
