//! Datasets as MCAP files.
//!
//! Layout (format version 1):
//! - header profile `farl.dataset`;
//! - metadata record `farl.dataset` with `format_version`, `task`, `obs_dim`, `act_dim`,
//!   `transitions`, `episodes` (the counts let a reader refuse a file with messages missing),
//!   and `benchmark_version` where the dataset has one ([`Dataset::benchmark_version`]; files
//!   without the key read back as `None`);
//! - channel `/farl/transitions`, schema `farl.Transition` (JSON Schema), one JSON message per
//!   transition, log time = transition index in ms;
//! - channel `/farl/episodes`, schema `farl.Episode`, one message per episode (id, kind, length,
//!   return, cost) for quick browsing in Foxglove.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{Dataset, DatasetError, DemoKind, TransitionRef};
use crate::error::{Error, Result};
use crate::io::mcap_json::{JsonMcapWriter, McapFile};

/// MCAP header profile and metadata record name of farl datasets.
pub const DATASET_PROFILE: &str = "farl.dataset";
/// Topic of the transition channel.
pub const TRANSITIONS_TOPIC: &str = "/farl/transitions";
/// Topic of the episode-summary channel.
pub const EPISODES_TOPIC: &str = "/farl/episodes";
const FORMAT_VERSION: &str = "1";

#[derive(Serialize)]
struct TransitionMsg<'a> {
    episode: u32,
    kind: DemoKind,
    obs: &'a [f32],
    action: &'a [f32],
    reward: f32,
    cost: f32,
    next_obs: &'a [f32],
    terminated: bool,
    truncated: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TransitionOwned {
    episode: u32,
    kind: DemoKind,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: f32,
    cost: f32,
    next_obs: Vec<f32>,
    terminated: bool,
    truncated: bool,
}

#[derive(Serialize)]
struct EpisodeMsg {
    episode: u32,
    kind: DemoKind,
    length: usize,
    #[serde(rename = "return")]
    ret: f32,
    cost: f32,
}

fn transition_schema() -> serde_json::Value {
    let arr = serde_json::json!({"type": "array", "items": {"type": "number"}});
    serde_json::json!({
        "title": "farl.Transition",
        "type": "object",
        "properties": {
            "episode": {"type": "integer"},
            "kind": {"type": "string", "enum": ["task", "recovery", "failure", "online"]},
            "obs": arr, "action": arr, "next_obs": arr,
            "reward": {"type": "number"},
            "cost": {"type": "number"},
            "terminated": {"type": "boolean"},
            "truncated": {"type": "boolean"}
        },
        "required": ["episode", "kind", "obs", "action", "reward", "cost", "next_obs", "terminated", "truncated"]
    })
}

fn episode_schema() -> serde_json::Value {
    serde_json::json!({
        "title": "farl.Episode",
        "type": "object",
        "properties": {
            "episode": {"type": "integer"},
            "kind": {"type": "string"},
            "length": {"type": "integer"},
            "return": {"type": "number"},
            "cost": {"type": "number"}
        },
        "required": ["episode", "kind", "length", "return", "cost"]
    })
}

const NS_PER_STEP: u64 = 1_000_000;

/// Name of the optional metadata record of [`Dataset::recording`].
const RECORDING_METADATA: &str = "farl.recording";

impl Dataset {
    /// Writes the dataset to `path` (via `path.tmp` + rename: an interrupted save never leaves a
    /// half-written file under the final name).
    pub fn save_mcap(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let episodes = self.episodes();
        let mut w = JsonMcapWriter::create(path, DATASET_PROFILE)?;
        let meta: BTreeMap<String, String> = [
            ("format_version", FORMAT_VERSION.to_string()),
            ("task", self.task.clone()),
            ("obs_dim", self.obs_dim.to_string()),
            ("act_dim", self.act_dim.to_string()),
            ("transitions", self.len().to_string()),
            ("episodes", episodes.len().to_string()),
        ]
        .into_iter()
        .chain(
            self.benchmark_version()
                .map(|v| ("benchmark_version", v.to_string())),
        )
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        w.write_metadata(DATASET_PROFILE, meta)?;
        if !self.recording().is_empty() {
            w.write_metadata(RECORDING_METADATA, self.recording().clone())?;
        }
        let tc = w.add_channel(TRANSITIONS_TOPIC, "farl.Transition", &transition_schema())?;
        let ec = w.add_channel(EPISODES_TOPIC, "farl.Episode", &episode_schema())?;
        for i in 0..self.len() {
            let t = self.get(i);
            w.write(
                tc,
                i as u64 * NS_PER_STEP,
                &TransitionMsg {
                    episode: t.episode,
                    kind: t.kind,
                    obs: t.obs,
                    action: t.action,
                    reward: t.reward,
                    cost: t.cost,
                    next_obs: t.next_obs,
                    terminated: t.terminated,
                    truncated: t.truncated,
                },
            )?;
        }
        for e in &episodes {
            w.write(
                ec,
                e.range.end.saturating_sub(1) as u64 * NS_PER_STEP,
                &EpisodeMsg {
                    episode: e.id,
                    kind: e.kind,
                    length: e.len(),
                    ret: e.ret,
                    cost: e.cost,
                },
            )?;
        }
        w.finish()
    }

    /// Reads a dataset written by [`Dataset::save_mcap`]. Truncated, corrupt and foreign files are
    /// errors naming the problem; a file whose message count disagrees with its metadata is
    /// refused rather than silently returning fewer transitions.
    pub fn load_mcap(path: impl AsRef<Path>) -> Result<Dataset> {
        Self::from_mcap(&McapFile::open(path.as_ref())?)
    }

    /// As [`Dataset::load_mcap`], for a file's bytes already in memory; `origin` names them in
    /// errors.
    pub fn from_mcap_bytes(origin: impl AsRef<Path>, bytes: Vec<u8>) -> Result<Dataset> {
        Self::from_mcap(&McapFile::from_bytes(origin.as_ref(), bytes)?)
    }

    fn from_mcap(file: &McapFile) -> Result<Dataset> {
        let path = file.path();
        let foreign = |detail: String| -> Error {
            DatasetError::Foreign {
                path: path.to_path_buf(),
                detail,
            }
            .into()
        };
        let corrupt = |detail: String| -> Error {
            DatasetError::Corrupt {
                path: path.to_path_buf(),
                detail,
            }
            .into()
        };
        let profile = file.profile()?;
        if profile != DATASET_PROFILE {
            return Err(foreign(format!(
                "MCAP profile is `{profile}`, expected `{DATASET_PROFILE}`"
            )));
        }
        let meta = file
            .metadata(DATASET_PROFILE)?
            .ok_or_else(|| foreign(format!("no `{DATASET_PROFILE}` metadata record")))?;
        let field = |k: &str| -> Result<&String> {
            meta.get(k)
                .ok_or_else(|| foreign(format!("metadata lacks `{k}`")))
        };
        let version = field("format_version")?;
        if version != FORMAT_VERSION {
            return Err(foreign(format!(
                "format version {version}, this farl reads version {FORMAT_VERSION}"
            )));
        }
        let num = |k: &str| -> Result<usize> {
            field(k)?
                .parse()
                .map_err(|_| corrupt(format!("metadata `{k}` is not a number")))
        };
        let (obs_dim, act_dim, expected) = (num("obs_dim")?, num("act_dim")?, num("transitions")?);
        // Sizes are bounded before anything is built from them: a crafted file's absurd
        // `obs_dim` must be an error, not an allocation that aborts a later consumer.
        for (key, value, max) in [
            ("obs_dim", obs_dim, crate::validate::MAX_DIM),
            ("act_dim", act_dim, crate::validate::MAX_DIM),
            ("transitions", expected, crate::validate::MAX_COUNT),
        ] {
            if value > max || (value == 0 && key != "transitions") {
                return Err(corrupt(format!(
                    "metadata `{key}` is {value}, outside 1..={max}"
                )));
            }
        }
        let benchmark_version = match meta.get("benchmark_version") {
            None => None,
            Some(v) => Some(v.parse::<u32>().map_err(|_| {
                corrupt(format!(
                    "metadata `benchmark_version` is `{v}`, not a number"
                ))
            })?),
        };
        let mut d = Dataset::new(field("task")?.clone(), obs_dim, act_dim)
            .with_benchmark_version(benchmark_version);
        for (k, v) in file.metadata(RECORDING_METADATA)?.unwrap_or_default() {
            d.set_recording(k, v);
        }
        let mut index = 0usize;
        file.for_each_message(|m| {
            if m.topic != TRANSITIONS_TOPIC {
                return Ok(());
            }
            let t: TransitionOwned = serde_json::from_slice(&m.data)
                .map_err(|e| corrupt(format!("transition {index}: {e}")))?;
            d.push(TransitionRef {
                obs: &t.obs,
                action: &t.action,
                reward: t.reward,
                cost: t.cost,
                next_obs: &t.next_obs,
                terminated: t.terminated,
                truncated: t.truncated,
                episode: t.episode,
                kind: t.kind,
            })
            .map_err(|e| corrupt(format!("transition {index}: {e}")))?;
            index += 1;
            Ok(())
        })?;
        if d.len() != expected {
            return Err(DatasetError::Truncated {
                path: path.to_path_buf(),
                detail: format!(
                    "metadata promises {expected} transitions, file holds {}",
                    d.len()
                ),
            }
            .into());
        }
        Ok(d)
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::sample_dataset;
    use super::*;

    fn saved(n: u32) -> (tempfile::TempDir, std::path::PathBuf, Dataset) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.mcap");
        let d = sample_dataset(n);
        d.save_mcap(&p).unwrap();
        (dir, p, d)
    }

    #[test]
    fn round_trip_is_exact() {
        let (_dir, p, d) = saved(6);
        let back = Dataset::load_mcap(&p).unwrap();
        assert_eq!(back, d);
        assert!(!crate::io::tmp_path(&p).exists());
    }

    #[test]
    fn the_benchmark_version_round_trips_and_files_without_it_have_none() {
        let (dir, p, d) = saved(2);
        assert_eq!(Dataset::load_mcap(&p).unwrap().benchmark_version(), None);
        let v2 = dir.path().join("v2.mcap");
        d.clone()
            .with_benchmark_version(Some(2))
            .save_mcap(&v2)
            .unwrap();
        let back = Dataset::load_mcap(&v2).unwrap();
        assert_eq!(back.benchmark_version(), Some(2));
        assert_eq!(
            back.filter_kind(DemoKind::Task).benchmark_version(),
            Some(2)
        );
        let crafted = dir.path().join("crafted.mcap");
        rewritten(&p, &crafted, None, |m| {
            m.insert("benchmark_version".into(), "two".into());
        });
        let err = Dataset::load_mcap(&crafted).unwrap_err().to_string();
        assert!(err.contains("`benchmark_version` is `two`"), "{err}");
        // Merging: no version takes the other's, two different ones are refused.
        let mut merged = Dataset::new(d.task(), d.obs_dim(), d.act_dim());
        merged.extend_from(&back).unwrap();
        assert_eq!(merged.benchmark_version(), Some(2));
        let v1 = d.with_benchmark_version(Some(1));
        let err = merged.extend_from(&v1).unwrap_err().to_string();
        assert!(
            err.contains("benchmark version 1 into data of version 2"),
            "{err}"
        );
    }

    #[test]
    fn how_the_data_was_recorded_round_trips_and_survives_a_merge() {
        let (dir, p, mut d) = saved(3);
        assert!(Dataset::load_mcap(&p).unwrap().recording().is_empty());
        d.set_recording("robot", "franka");
        d.set_recording("teleop", "spacemouse");
        let rec = dir.path().join("rec.mcap");
        d.save_mcap(&rec).unwrap();
        let back = Dataset::load_mcap(&rec).unwrap();
        assert_eq!(
            back.recording().get("teleop").map(String::as_str),
            Some("spacemouse")
        );
        assert_eq!(back, d);
        let mut merged = Dataset::new(d.task(), d.obs_dim(), d.act_dim());
        merged.extend_from(&back).unwrap();
        assert_eq!(merged.recording(), d.recording());
    }

    #[test]
    fn empty_dataset_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("e.mcap");
        let d = Dataset::new("empty", 4, 1);
        d.save_mcap(&p).unwrap();
        assert_eq!(Dataset::load_mcap(&p).unwrap(), d);
    }

    #[test]
    fn truncated_file_is_refused_at_every_cut() {
        let (dir, p, _) = saved(6);
        let bytes = std::fs::read(&p).unwrap();
        let cut = dir.path().join("cut.mcap");
        for len in [
            9,
            64,
            bytes.len() / 3,
            bytes.len() / 2,
            bytes.len() - 9,
            bytes.len() - 1,
        ] {
            std::fs::write(&cut, &bytes[..len]).unwrap();
            let err = Dataset::load_mcap(&cut).unwrap_err().to_string();
            assert!(err.contains("truncated"), "cut at {len}: {err}");
        }
    }

    #[test]
    fn corrupt_bytes_are_refused() {
        let (dir, p, _) = saved(6);
        let bytes = std::fs::read(&p).unwrap();
        let bad = dir.path().join("bad.mcap");
        // Flip bytes throughout the file (past the start magic, before the footer's own CRC field):
        // every variant must be refused with an error, never a panic or an abort, and never be
        // returned as data.
        for pos in (8..bytes.len() - 12).step_by(7) {
            let mut b = bytes.clone();
            b[pos] ^= 0x5A;
            std::fs::write(&bad, &b).unwrap();
            let err = Dataset::load_mcap(&bad)
                .err()
                .unwrap_or_else(|| panic!("flip at {pos} of {} was accepted", bytes.len()));
            let msg = err.to_string();
            assert!(
                msg.contains("corrupt")
                    || msg.contains("truncated")
                    || msg.contains("not a farl dataset"),
                "flip at {pos}: {msg}"
            );
        }
    }

    /// `src` written again by the MCAP crate's own writer with `compression`, as another tool
    /// would write it, with `meta` replacing the farl metadata record.
    fn rewritten(
        src: &Path,
        dst: &Path,
        compression: Option<mcap::Compression>,
        meta: impl FnOnce(&mut BTreeMap<String, String>),
    ) {
        let file = McapFile::open(src).unwrap();
        let mut metadata = file.metadata(DATASET_PROFILE).unwrap().unwrap();
        meta(&mut metadata);
        let bytes = std::fs::read(src).unwrap();
        let out = std::io::BufWriter::new(std::fs::File::create(dst).unwrap());
        let mut w = mcap::WriteOptions::new()
            .profile(DATASET_PROFILE)
            .compression(compression)
            .create(out)
            .unwrap();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            w.write(&m.unwrap()).unwrap();
        }
        w.write_metadata(&mcap::records::Metadata {
            name: DATASET_PROFILE.into(),
            metadata,
        })
        .unwrap();
        w.finish().unwrap();
    }

    #[test]
    fn zstd_and_uncompressed_files_of_another_writer_load() {
        let (dir, p, d) = saved(5);
        for compression in [Some(mcap::Compression::Zstd), None] {
            let other = dir.path().join("other.mcap");
            rewritten(&p, &other, compression, |_| {});
            assert_eq!(Dataset::load_mcap(&other).unwrap(), d, "{compression:?}");
        }
    }

    #[test]
    fn absurd_sizes_in_valid_metadata_are_refused() {
        let (dir, p, _) = saved(3);
        let other = dir.path().join("crafted.mcap");
        for (key, value) in [
            ("obs_dim", "8000000000000000000"),
            ("obs_dim", "0"),
            ("act_dim", "70000"),
            ("transitions", "18446744073709551615"),
        ] {
            rewritten(&p, &other, Some(mcap::Compression::Lz4), |m| {
                m.insert(key.into(), value.into());
            });
            let err = Dataset::load_mcap(&other).unwrap_err().to_string();
            assert!(
                err.contains(&format!("`{key}` is {value}, outside")),
                "{key}={value}: {err}"
            );
        }
    }

    #[test]
    fn foreign_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.mcap");
        std::fs::write(&p, b"PK\x03\x04 definitely a zip file").unwrap();
        let err = Dataset::load_mcap(&p).unwrap_err().to_string();
        assert!(err.contains("not an MCAP file"), "{err}");
        // A valid MCAP with another profile (e.g. a ROS bag converted to MCAP).
        let w = JsonMcapWriter::create(&p, "ros2").unwrap();
        w.finish().unwrap();
        let err = Dataset::load_mcap(&p).unwrap_err().to_string();
        assert!(
            err.contains("not a farl dataset") && err.contains("ros2"),
            "{err}"
        );
    }
}
