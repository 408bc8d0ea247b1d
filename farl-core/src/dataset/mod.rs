//! Columnar transition datasets: demonstrations (task, recovery, failure) and online rollouts,
//! with `ndarray` views for batching, per-episode iteration, statistics and observation
//! normalisation. Stored as MCAP ([`Dataset::save_mcap`], [`Dataset::load_mcap`]).

mod mcap_store;

use std::ops::Range;
use std::path::PathBuf;

use ndarray::{ArrayView1, ArrayView2};
use serde::{Deserialize, Serialize};

pub use mcap_store::{DATASET_PROFILE, EPISODES_TOPIC, TRANSITIONS_TOPIC};

/// Which demonstration set a transition belongs to (paper §Method: three demo kinds).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DemoKind {
    /// Successful task completion (demos of a medium policy).
    Task,
    /// Escaping from near-failure states.
    Recovery,
    /// State-action sequences that lead to failures (labelled with cost).
    Failure,
    /// Collected online during fine-tuning.
    Online,
}

impl DemoKind {
    /// All kinds in a fixed order.
    pub const ALL: [DemoKind; 4] = [
        DemoKind::Task,
        DemoKind::Recovery,
        DemoKind::Failure,
        DemoKind::Online,
    ];

    /// Lower-case name (`task`, `recovery`, ...).
    pub fn as_str(self) -> &'static str {
        match self {
            DemoKind::Task => "task",
            DemoKind::Recovery => "recovery",
            DemoKind::Failure => "failure",
            DemoKind::Online => "online",
        }
    }
}

impl std::str::FromStr for DemoKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        DemoKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| {
                format!("unknown demo kind `{s}` (expected task, recovery, failure or online)")
            })
    }
}

/// Errors of dataset construction and storage.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The file does not start with the MCAP magic.
    #[error("{} is not an MCAP file", path.display())]
    NotMcap {
        /// The file.
        path: PathBuf,
    },
    /// The file ends early (an interrupted write, a partial copy).
    #[error("{} is truncated: {detail}", path.display())]
    Truncated {
        /// The file.
        path: PathBuf,
        /// What is missing.
        detail: String,
    },
    /// Bytes that do not decode (bad CRC, broken record, malformed JSON message).
    #[error("{} is corrupt: {detail}", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What did not decode.
        detail: String,
    },
    /// A valid MCAP file that is not a farl dataset (or of another format version).
    #[error("{} is not a farl dataset: {detail}", path.display())]
    Foreign {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        detail: String,
    },
    /// A valid MCAP file using a feature farl does not read (e.g. another chunk compression).
    #[error("{} uses what farl does not support: {detail}", path.display())]
    Unsupported {
        /// The file.
        path: PathBuf,
        /// What is unsupported.
        detail: String,
    },
    /// The MCAP writer failed.
    #[error("writing {} failed: {detail}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The writer's message.
        detail: String,
    },
    /// A transition that does not fit the dataset (wrong length, non-finite values).
    #[error("invalid transition: {0}")]
    InvalidTransition(String),
}

/// A borrowed transition, used to push into and read from a [`Dataset`] without allocating.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TransitionRef<'a> {
    /// s_t
    pub obs: &'a [f32],
    /// a_t (the executed action)
    pub action: &'a [f32],
    /// r_t
    pub reward: f32,
    /// c_t ∈ {0, 1}
    pub cost: f32,
    /// s_{t+1}
    pub next_obs: &'a [f32],
    /// Episode ended by the task or a failure.
    pub terminated: bool,
    /// Episode cut by the time limit.
    pub truncated: bool,
    /// Episode this transition belongs to.
    pub episode: u32,
    /// Demonstration kind.
    pub kind: DemoKind,
}

/// A contiguous run of transitions of one episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// Episode id.
    pub id: u32,
    /// Its kind.
    pub kind: DemoKind,
    /// Indices of its transitions.
    pub range: Range<usize>,
    /// Sum of rewards.
    pub ret: f32,
    /// Sum of costs.
    pub cost: f32,
}

impl Episode {
    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.range.len()
    }
    /// True for an episode with no transitions (never produced by [`Dataset::episodes`]).
    pub fn is_empty(&self) -> bool {
        self.range.is_empty()
    }
    /// At least one cost-1 step.
    pub fn has_failure(&self) -> bool {
        self.cost > 0.0
    }
}

/// Summary statistics, as printed by `farl data info`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetStats {
    /// Task name.
    pub task: String,
    /// Number of transitions.
    pub transitions: usize,
    /// Number of episodes.
    pub episodes: usize,
    /// Episodes per kind (`task`, `recovery`, ...), kinds with none omitted.
    pub episodes_per_kind: std::collections::BTreeMap<String, usize>,
    /// Fraction of transitions with cost 1.
    pub cost_fraction: f64,
    /// Episodes containing at least one failure.
    pub failure_episodes: usize,
    /// Mean episode return.
    pub mean_return: f64,
    /// Per-dimension observation mean.
    pub obs_mean: Vec<f32>,
    /// Per-dimension observation standard deviation.
    pub obs_std: Vec<f32>,
}

/// Running-free observation normaliser: `(obs - mean) / std`, std floored to avoid blow-ups on
/// constant dimensions (e.g. the zero padding of FailureBench observations).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObsNormalizer {
    /// Per-dimension mean.
    pub mean: Vec<f32>,
    /// Per-dimension standard deviation (≥ `min_std`).
    pub std: Vec<f32>,
}

impl ObsNormalizer {
    /// Smallest std used, so constant dimensions map to 0 instead of dividing by zero.
    pub const MIN_STD: f32 = 1e-3;

    /// The identity normaliser for `dim` dimensions.
    pub fn identity(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }

    /// Std of an ignored dimension: large enough that any observation value normalises to ~0
    /// (|x| ≤ 1e3 gives ≤ 1e-6), finite so that checkpoints stay plain JSON.
    pub const IGNORED_STD: f32 = 1e9;

    /// This normaliser with `dims` held at ~0, for a network that must not read them (e.g. a
    /// cloned policy and the echo of the previous action, see `farl_envs::action_echo_dims`).
    pub fn ignoring(mut self, dims: &[usize]) -> Self {
        for &d in dims {
            if d < self.mean.len() {
                self.mean[d] = 0.0;
                self.std[d] = Self::IGNORED_STD;
            }
        }
        self
    }

    /// Largest |normalised value|: an observation further than this many standard deviations
    /// from the offline data's mean is clamped to it. It is far beyond anything in the offline
    /// data (FailureBench's task demos reach 11.5 σ, the puck's yaw in failure demos 24 σ), so
    /// it never changes what a network learns from, only physically broken states: a puck
    /// pushed off the table falls to z = −37 m where the demos' z std is the 1e-3 floor, a
    /// normalised −37,000 whose squared error drowned every other row of a world-model batch.
    pub const CLIP: f32 = 100.0;

    /// Dimension `d` of an observation, normalised and clamped to ±[`Self::CLIP`].
    #[inline]
    pub fn normalize(&self, d: usize, x: f32) -> f32 {
        ((x - self.mean[d]) / self.std[d]).clamp(-Self::CLIP, Self::CLIP)
    }

    /// Normalises `obs` in place (see [`Self::normalize`]).
    pub fn apply(&self, obs: &mut [f32]) {
        for (d, o) in obs.iter_mut().enumerate().take(self.mean.len()) {
            *o = self.normalize(d, *o);
        }
    }
}

/// Columnar transitions of one task. Episodes are stored contiguously, in push order.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    task: String,
    obs_dim: usize,
    act_dim: usize,
    obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    costs: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    episode: Vec<u32>,
    kind: Vec<DemoKind>,
    benchmark_version: Option<u32>,
    recording: std::collections::BTreeMap<String, String>,
}

impl Dataset {
    /// An empty dataset for a task with the given sizes.
    pub fn new(task: impl Into<String>, obs_dim: usize, act_dim: usize) -> Self {
        Self {
            task: task.into(),
            obs_dim,
            act_dim,
            obs: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            costs: Vec::new(),
            next_obs: Vec::new(),
            terminated: Vec::new(),
            truncated: Vec::new(),
            episode: Vec::new(),
            kind: Vec::new(),
            benchmark_version: None,
            recording: Default::default(),
        }
    }

    /// The version of the benchmark whose env recorded the data (FailureBench's
    /// `farl_envs::FAILUREBENCH_VERSION` for its tasks), stored in the MCAP metadata as
    /// `benchmark_version`; `None` (the default) for data of other envs and files written before
    /// benchmarks had versions. Consumers decide what a missing or another version means.
    pub fn benchmark_version(&self) -> Option<u32> {
        self.benchmark_version
    }

    /// Sets [`benchmark_version`](Dataset::benchmark_version).
    pub fn set_benchmark_version(&mut self, version: Option<u32>) {
        self.benchmark_version = version;
    }

    /// How the data was recorded, as text pairs (empty by default): for demos recorded on an
    /// arm, the robot, its address, the teleoperation device, the estimator and the operator's
    /// labels per episode. Stored in the MCAP file as the `farl.recording` metadata record; a
    /// merged dataset keeps the first one's.
    pub fn recording(&self) -> &std::collections::BTreeMap<String, String> {
        &self.recording
    }

    /// Sets one [`recording`](Dataset::recording) entry.
    pub fn set_recording(&mut self, key: impl Into<String>, value: impl Into<String>) {
        self.recording.insert(key.into(), value.into());
    }

    /// This dataset with [`benchmark_version`](Dataset::benchmark_version) `version`.
    pub fn with_benchmark_version(mut self, version: Option<u32>) -> Self {
        self.benchmark_version = version;
        self
    }

    /// Task name.
    pub fn task(&self) -> &str {
        &self.task
    }
    /// Observation length.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    /// Action length.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }
    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Appends a transition. Refuses wrong lengths and non-finite numbers, which would otherwise
    /// poison training or be written to disk as JSON `null`.
    pub fn push(&mut self, t: TransitionRef<'_>) -> Result<(), DatasetError> {
        let check = |name: &str, v: &[f32], n: usize| -> Result<(), DatasetError> {
            if v.len() != n {
                return Err(DatasetError::InvalidTransition(format!(
                    "{name} has {} values, dataset expects {n}",
                    v.len()
                )));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(DatasetError::InvalidTransition(format!(
                    "{name}[{i}] is {} (not finite)",
                    v[i]
                )));
            }
            Ok(())
        };
        check("obs", t.obs, self.obs_dim)?;
        check("action", t.action, self.act_dim)?;
        check("next_obs", t.next_obs, self.obs_dim)?;
        check("reward/cost", &[t.reward, t.cost], 2)?;
        self.obs.extend_from_slice(t.obs);
        self.actions.extend_from_slice(t.action);
        self.next_obs.extend_from_slice(t.next_obs);
        self.rewards.push(t.reward);
        self.costs.push(t.cost);
        self.terminated.push(t.terminated);
        self.truncated.push(t.truncated);
        self.episode.push(t.episode);
        self.kind.push(t.kind);
        Ok(())
    }

    /// Transition `i`.
    pub fn get(&self, i: usize) -> TransitionRef<'_> {
        let (o, a) = (self.obs_dim, self.act_dim);
        TransitionRef {
            obs: &self.obs[i * o..(i + 1) * o],
            action: &self.actions[i * a..(i + 1) * a],
            reward: self.rewards[i],
            cost: self.costs[i],
            next_obs: &self.next_obs[i * o..(i + 1) * o],
            terminated: self.terminated[i],
            truncated: self.truncated[i],
            episode: self.episode[i],
            kind: self.kind[i],
        }
    }

    /// Observations as an `(n, obs_dim)` view.
    pub fn obs(&self) -> ArrayView2<'_, f32> {
        ArrayView2::from_shape((self.len(), self.obs_dim), &self.obs).expect("consistent columns")
    }
    /// Actions as an `(n, act_dim)` view.
    pub fn actions(&self) -> ArrayView2<'_, f32> {
        ArrayView2::from_shape((self.len(), self.act_dim), &self.actions)
            .expect("consistent columns")
    }
    /// Next observations as an `(n, obs_dim)` view.
    pub fn next_obs(&self) -> ArrayView2<'_, f32> {
        ArrayView2::from_shape((self.len(), self.obs_dim), &self.next_obs)
            .expect("consistent columns")
    }
    /// Rewards.
    pub fn rewards(&self) -> ArrayView1<'_, f32> {
        ArrayView1::from(&self.rewards)
    }
    /// Costs.
    pub fn costs(&self) -> ArrayView1<'_, f32> {
        ArrayView1::from(&self.costs)
    }
    /// Terminated flags.
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }
    /// Truncated flags.
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }
    /// Episode id per transition.
    pub fn episode_ids(&self) -> &[u32] {
        &self.episode
    }
    /// Kind per transition.
    pub fn kinds(&self) -> &[DemoKind] {
        &self.kind
    }

    /// The next unused episode id (for appending new episodes).
    pub fn next_episode_id(&self) -> u32 {
        self.episode.iter().max().map_or(0, |m| m + 1)
    }

    /// Episodes as contiguous runs of equal episode id.
    pub fn episodes(&self) -> Vec<Episode> {
        let mut out = Vec::new();
        let mut start = 0;
        for i in 1..=self.len() {
            if i == self.len() || self.episode[i] != self.episode[start] {
                let range = start..i;
                out.push(Episode {
                    id: self.episode[start],
                    kind: self.kind[start],
                    ret: self.rewards[range.clone()].iter().sum(),
                    cost: self.costs[range.clone()].iter().sum(),
                    range,
                });
                start = i;
            }
        }
        out
    }

    /// Appends every transition of `other`, renumbering its episodes after ours. A dataset without
    /// a [`benchmark_version`](Dataset::benchmark_version) takes `other`'s; two different
    /// versions are refused.
    pub fn extend_from(&mut self, other: &Dataset) -> Result<(), DatasetError> {
        if other.obs_dim != self.obs_dim || other.act_dim != self.act_dim {
            return Err(DatasetError::InvalidTransition(format!(
                "cannot merge a {}x{} dataset into a {}x{} one",
                other.obs_dim, other.act_dim, self.obs_dim, self.act_dim
            )));
        }
        match (self.benchmark_version, other.benchmark_version) {
            (Some(a), Some(b)) if a != b => {
                return Err(DatasetError::InvalidTransition(format!(
                    "cannot merge data of benchmark version {b} into data of version {a}"
                )));
            }
            (None, v) => self.benchmark_version = v,
            _ => {}
        }
        if self.recording.is_empty() {
            self.recording = other.recording.clone();
        }
        let offset = self.next_episode_id();
        for i in 0..other.len() {
            let mut t = other.get(i);
            t.episode += offset;
            self.push(t)?;
        }
        Ok(())
    }

    /// The transitions of one kind, as a new dataset.
    pub fn filter_kind(&self, kind: DemoKind) -> Dataset {
        let mut out = Dataset::new(self.task.clone(), self.obs_dim, self.act_dim)
            .with_benchmark_version(self.benchmark_version);
        for i in (0..self.len()).filter(|&i| self.kind[i] == kind) {
            out.push(self.get(i)).expect("already validated");
        }
        out
    }

    /// Observation mean/std over all transitions.
    pub fn obs_normalizer(&self) -> ObsNormalizer {
        let n = self.len().max(1) as f64;
        let mut mean = vec![0.0f64; self.obs_dim];
        let mut sq = vec![0.0f64; self.obs_dim];
        for row in self.obs.chunks_exact(self.obs_dim.max(1)) {
            for (j, &v) in row.iter().enumerate() {
                mean[j] += v as f64;
                sq[j] += (v as f64) * (v as f64);
            }
        }
        let mean: Vec<f64> = mean.iter().map(|m| m / n).collect();
        let std = sq
            .iter()
            .zip(&mean)
            .map(|(s, m)| ((s / n - m * m).max(0.0).sqrt() as f32).max(ObsNormalizer::MIN_STD))
            .collect();
        ObsNormalizer {
            mean: mean.into_iter().map(|m| m as f32).collect(),
            std,
        }
    }

    /// Counts, kinds, cost fraction, returns and observation statistics.
    pub fn stats(&self) -> DatasetStats {
        let eps = self.episodes();
        let mut per_kind = std::collections::BTreeMap::new();
        for e in &eps {
            *per_kind.entry(e.kind.as_str().to_string()).or_insert(0) += 1;
        }
        let norm = self.obs_normalizer();
        DatasetStats {
            task: self.task.clone(),
            transitions: self.len(),
            episodes: eps.len(),
            episodes_per_kind: per_kind,
            cost_fraction: self.costs.iter().filter(|&&c| c > 0.0).count() as f64
                / self.len().max(1) as f64,
            failure_episodes: eps.iter().filter(|e| e.has_failure()).count(),
            mean_return: eps.iter().map(|e| e.ret as f64).sum::<f64>() / eps.len().max(1) as f64,
            obs_mean: norm.mean,
            obs_std: norm.std,
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    #[test]
    fn ignored_dimensions_normalise_to_zero_and_the_others_are_kept() {
        let n = ObsNormalizer {
            mean: vec![1.0, 2.0, 3.0],
            std: vec![0.5, 1.0, 2.0],
        }
        .ignoring(&[1, 7]);
        for x in [-100.0f32, 0.0, 2.0, 350.0] {
            let mut o = [2.0, x, 5.0];
            n.apply(&mut o);
            assert_eq!((o[0], o[2]), (2.0, 1.0));
            assert!(o[1].abs() < 1e-6, "ignored dimension read {x} as {}", o[1]);
        }
        // Checkpoints are JSON: the ignored std must stay a finite number.
        assert!(n.std.iter().all(|s| s.is_finite()));
    }

    #[test]
    fn far_out_of_distribution_values_are_clamped_and_the_rest_kept() {
        // z of a resting puck (std at the floor) and a hand coordinate.
        let n = ObsNormalizer {
            mean: vec![0.02, 0.5],
            std: vec![ObsNormalizer::MIN_STD, 0.1],
        };
        // A puck fallen off the table to z = −37 m, a hand 0.3 m off: −100 (clamped), 3 (kept).
        let mut o = [-37.0, 0.8];
        n.apply(&mut o);
        assert_eq!(o[0], -ObsNormalizer::CLIP);
        assert!((o[1] - 3.0).abs() < 1e-5, "{}", o[1]);
        // 25 σ, as far as a spinning puck's yaw goes in failure demos: kept.
        let mut o = [0.045, -1e6];
        n.apply(&mut o);
        assert!((o[0] - 25.0).abs() < 1e-3, "{}", o[0]);
        assert_eq!(o[1], -ObsNormalizer::CLIP);
        assert_eq!(n.normalize(0, 1e9), ObsNormalizer::CLIP);
    }

    /// A small dataset: `episodes` episodes of 5 steps, alternating kinds, the last step of odd
    /// episodes a failure.
    pub fn sample_dataset(episodes: u32) -> Dataset {
        let mut d = Dataset::new("unit", 3, 2);
        for e in 0..episodes {
            let kind = if e % 2 == 0 {
                DemoKind::Task
            } else {
                DemoKind::Failure
            };
            for t in 0..5 {
                let x = e as f32 + t as f32 * 0.1;
                let fail = e % 2 == 1 && t == 4;
                d.push(TransitionRef {
                    obs: &[x, -x, 0.5],
                    action: &[0.1 * t as f32, -0.3],
                    reward: 1.0 / (1.0 + t as f32),
                    cost: fail as u8 as f32,
                    next_obs: &[x + 0.1, -x - 0.1, 0.5],
                    terminated: fail,
                    truncated: !fail && t == 4,
                    episode: e,
                    kind,
                })
                .unwrap();
            }
        }
        d
    }

    #[test]
    fn episodes_and_stats() {
        let d = sample_dataset(4);
        assert_eq!(d.len(), 20);
        let eps = d.episodes();
        assert_eq!(eps.len(), 4);
        assert_eq!(eps[1].range, 5..10);
        assert!(eps[1].has_failure() && !eps[0].has_failure());
        let s = d.stats();
        assert_eq!(s.failure_episodes, 2);
        assert_eq!(s.episodes_per_kind["task"], 2);
        assert!((s.cost_fraction - 0.1).abs() < 1e-12);
        // Constant third dimension: std floored, not zero.
        assert_eq!(s.obs_std[2], ObsNormalizer::MIN_STD);
        assert_eq!(d.obs().shape(), &[20, 3]);
        assert_eq!(d.actions()[(3, 0)], 0.1 * 3.0f32);
    }

    #[test]
    fn push_refuses_non_finite_and_wrong_length() {
        let mut d = Dataset::new("unit", 2, 1);
        let bad = TransitionRef {
            obs: &[0.0, f32::NAN],
            action: &[0.0],
            reward: 0.0,
            cost: 0.0,
            next_obs: &[0.0, 0.0],
            terminated: false,
            truncated: false,
            episode: 0,
            kind: DemoKind::Task,
        };
        let e = d.push(bad).unwrap_err().to_string();
        assert!(e.contains("obs[1] is NaN"), "{e}");
        let e = d
            .push(TransitionRef { obs: &[0.0], ..bad })
            .unwrap_err()
            .to_string();
        assert!(e.contains("obs has 1 values"), "{e}");
        assert!(d.is_empty());
    }

    #[test]
    fn extend_renumbers_and_filter_selects() {
        let mut a = sample_dataset(2);
        let b = sample_dataset(2);
        a.extend_from(&b).unwrap();
        assert_eq!(a.episodes().len(), 4);
        assert_eq!(a.episode_ids()[10], 2);
        let f = a.filter_kind(DemoKind::Failure);
        assert_eq!(f.len(), 10);
        assert!(f.kinds().iter().all(|&k| k == DemoKind::Failure));
    }
}
