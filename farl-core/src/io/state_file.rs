//! One-file training state: named `f32` arrays (optimiser moments, a partial rollout) and named
//! JSON values (counters, flags, random streams), written atomically and checked on load. What
//! a network's checkpoint is to its weights, this is to the rest of a learner mid-run, so that a
//! session saved after an episode continues exactly where it stood.
//!
//! Layout (little-endian): `b"FARLSTAT"`, format version `u32`, header length `u64`, header JSON
//! (`kind`, `values`, and the arrays' names and lengths in order), the arrays' values
//! `f32 × Σ len`, CRC-32 `u32` of everything before it. Loading checks the magic, version, CRC,
//! kind and that the lengths add up to the file, and names what does not match; reading an array
//! or value names the one missing or of the wrong length or type.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::rng::{FarlRng, RngState};

const MAGIC: &[u8; 8] = b"FARLSTAT";
const VERSION: u32 = 1;

#[derive(Serialize, Deserialize)]
struct Header {
    kind: String,
    values: BTreeMap<String, serde_json::Value>,
    arrays: Vec<(String, usize)>,
}

/// A learner's (or any component's) training state, built up and then saved, or loaded and then
/// read back by name.
#[derive(Clone, Debug)]
pub struct StateFile {
    kind: String,
    origin: PathBuf,
    values: BTreeMap<String, serde_json::Value>,
    arrays: BTreeMap<String, Vec<f32>>,
}

impl StateFile {
    /// An empty state of `kind` (e.g. `ppo`), checked again on load.
    pub fn new(kind: &str) -> Self {
        Self {
            kind: kind.into(),
            origin: PathBuf::new(),
            values: BTreeMap::new(),
            arrays: BTreeMap::new(),
        }
    }

    /// Stores `value` under `name` (replacing any).
    pub fn put<T: Serialize + ?Sized>(&mut self, name: &str, value: &T) -> Result<()> {
        let v = serde_json::to_value(value).map_err(|e| self.error(format!("`{name}`: {e}")))?;
        self.values.insert(name.into(), v);
        Ok(())
    }

    /// The value stored under `name`.
    pub fn get<T: DeserializeOwned>(&self, name: &str) -> Result<T> {
        let v = self
            .values
            .get(name)
            .ok_or_else(|| self.error(format!("no value `{name}`")))?;
        T::deserialize(v).map_err(|e| self.error(format!("value `{name}`: {e}")))
    }

    /// Stores where `rng` stands in its stream under `name`.
    pub fn put_rng(&mut self, name: &str, rng: &FarlRng) -> Result<()> {
        self.put(name, &RngState::of(rng))
    }

    /// The generator stored under `name`, at the position it was saved at.
    pub fn rng(&self, name: &str) -> Result<FarlRng> {
        self.get::<RngState>(name)?
            .restore()
            .ok_or_else(|| self.error(format!("random stream `{name}` is malformed")))
    }

    /// Stores a copy of `values` as the array `name` (replacing any).
    pub fn put_array(&mut self, name: &str, values: &[f32]) {
        self.arrays.insert(name.into(), values.to_vec());
    }

    /// The array `name`, which must hold exactly `len` values.
    pub fn array(&self, name: &str, len: usize) -> Result<&[f32]> {
        let a = self
            .arrays
            .get(name)
            .ok_or_else(|| self.error(format!("no array `{name}`")))?;
        if a.len() != len {
            return Err(self.error(format!(
                "array `{name}` holds {} values, {len} expected",
                a.len()
            )));
        }
        Ok(a)
    }

    /// The array `name` whatever its length (the caller checks it against what it restores).
    pub fn array_any(&self, name: &str) -> Result<&[f32]> {
        self.arrays
            .get(name)
            .map(Vec::as_slice)
            .ok_or_else(|| self.error(format!("no array `{name}`")))
    }

    /// An error about this state, naming its file (after [`StateFile::load`]) and `reason`.
    pub fn error(&self, reason: impl Into<String>) -> Error {
        let origin = match self.origin.as_os_str().is_empty() {
            true => format!("{} state", self.kind),
            false => self.origin.display().to_string(),
        };
        Error::Config {
            context: origin,
            message: reason.into(),
        }
    }

    /// Writes the state to `path` atomically (temp file + rename).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let header = Header {
            kind: self.kind.clone(),
            values: self.values.clone(),
            arrays: self
                .arrays
                .iter()
                .map(|(k, v)| (k.clone(), v.len()))
                .collect(),
        };
        let hjson = serde_json::to_vec(&header).map_err(|e| self.error(e.to_string()))?;
        let scalars: usize = self.arrays.values().map(Vec::len).sum();
        let mut bytes = Vec::with_capacity(24 + hjson.len() + 4 * scalars + 4);
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&VERSION.to_le_bytes());
        bytes.extend_from_slice(&(hjson.len() as u64).to_le_bytes());
        bytes.extend_from_slice(&hjson);
        for a in self.arrays.values() {
            for v in a {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        let crc = crc32fast::hash(&bytes);
        bytes.extend_from_slice(&crc.to_le_bytes());
        super::write_atomic(path.as_ref(), &bytes)
    }

    /// Reads a state of `kind` from `path`, refusing a truncated, corrupt or foreign file.
    pub fn load(path: impl AsRef<Path>, kind: &str) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let bad = |reason: String| Error::Config {
            context: path.display().to_string(),
            message: reason,
        };
        if bytes.len() < 24 || &bytes[..8] != MAGIC {
            return Err(bad("not a farl training state (bad magic)".into()));
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
        if version != VERSION {
            return Err(bad(format!(
                "state format version {version}, this build reads {VERSION}"
            )));
        }
        let (body, crc) = bytes.split_at(bytes.len() - 4);
        if crc32fast::hash(body) != u32::from_le_bytes(crc.try_into().expect("4 bytes")) {
            return Err(bad(
                "checksum mismatch: the file is corrupt or truncated".into()
            ));
        }
        let hlen = u64::from_le_bytes(body[12..20].try_into().expect("8 bytes"));
        let header_end = usize::try_from(hlen)
            .ok()
            .and_then(|h| h.checked_add(20))
            .filter(|&end| end <= body.len())
            .ok_or_else(|| bad(format!("header length {hlen} runs past the file")))?;
        let header: Header = serde_json::from_slice(&body[20..header_end])
            .map_err(|e| bad(format!("header does not parse: {e}")))?;
        if header.kind != kind {
            return Err(bad(format!(
                "holds the state of a `{}`, not of a `{kind}`",
                header.kind
            )));
        }
        let payload = &body[header_end..];
        let scalars = header
            .arrays
            .iter()
            .try_fold(0usize, |acc, (_, n)| acc.checked_add(*n));
        if scalars.and_then(|s| s.checked_mul(4)) != Some(payload.len()) {
            return Err(bad(format!(
                "the arrays' lengths do not add up to the file's {} value bytes",
                payload.len()
            )));
        }
        let mut values = payload
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")));
        let mut arrays = BTreeMap::new();
        for (name, n) in header.arrays {
            arrays.insert(name, values.by_ref().take(n).collect());
        }
        Ok(Self {
            kind: header.kind,
            origin: path.to_path_buf(),
            values: header.values,
            arrays,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> StateFile {
        let mut s = StateFile::new("ppo");
        s.put("updates", &7u64).unwrap();
        s.put("flags", &vec![true, false]).unwrap();
        s.put_array("m", &[1.0, -2.5, f32::MIN_POSITIVE]);
        s.put_array("empty", &[]);
        s
    }

    #[test]
    fn a_saved_state_loads_back_bit_for_bit() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.state");
        sample().save(&p).unwrap();
        let s = StateFile::load(&p, "ppo").unwrap();
        assert_eq!(s.get::<u64>("updates").unwrap(), 7);
        assert_eq!(s.get::<Vec<bool>>("flags").unwrap(), vec![true, false]);
        assert_eq!(s.array("m", 3).unwrap(), &[1.0, -2.5, f32::MIN_POSITIVE]);
        assert!(s.array("empty", 0).unwrap().is_empty());
    }

    #[test]
    fn missing_mistyped_and_mis_sized_entries_are_named() {
        let s = sample();
        let msg = |e: Error| e.to_string();
        assert!(msg(s.get::<u64>("epochs").unwrap_err()).contains("no value `epochs`"));
        assert!(msg(s.get::<String>("updates").unwrap_err()).contains("value `updates`"));
        assert!(msg(s.array("m", 4).unwrap_err()).contains("holds 3 values, 4 expected"));
        assert!(msg(s.array("v", 3).unwrap_err()).contains("no array `v`"));
    }

    #[test]
    fn corrupt_truncated_and_foreign_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.state");
        sample().save(&p).unwrap();
        let good = std::fs::read(&p).unwrap();
        let err = |bytes: &[u8], kind: &str| {
            std::fs::write(&p, bytes).unwrap();
            StateFile::load(&p, kind).unwrap_err().to_string()
        };
        assert!(err(&good, "cpo").contains("not of a `cpo`"));
        let mut flipped = good.clone();
        flipped[30] ^= 1;
        assert!(err(&flipped, "ppo").contains("checksum"));
        assert!(err(&good[..good.len() - 9], "ppo").contains("checksum"));
        assert!(err(b"FARLCKPT\x01\0\0\0", "ppo").contains("bad magic"));
        // A crafted header whose lengths do not match the payload, with a valid checksum.
        let mut crafted = good[..good.len() - 4 - 12].to_vec();
        let crc = crc32fast::hash(&crafted);
        crafted.extend_from_slice(&crc.to_le_bytes());
        assert!(err(&crafted, "ppo").contains("do not add up"));
        let mut huge = good[..12].to_vec();
        huge.extend_from_slice(&u64::MAX.to_le_bytes());
        huge.extend_from_slice(b"{}");
        let crc = crc32fast::hash(&huge);
        huge.extend_from_slice(&crc.to_le_bytes());
        assert!(err(&huge, "ppo").contains("runs past the file"));
    }
}
