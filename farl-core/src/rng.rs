//! Seeding conventions. Every stochastic component takes an explicit `u64` seed and derives the
//! seeds of its parts from it, so the same seed gives the same result on one machine.

use rand::SeedableRng;

/// The RNG farl components use: fast, small, reproducible across platforms.
pub type FarlRng = rand_chacha::ChaCha8Rng;

/// Builds the standard RNG from a seed.
pub fn rng_from_seed(seed: u64) -> FarlRng {
    FarlRng::seed_from_u64(seed)
}

/// Where a [`FarlRng`] stands in its stream: saved with a session so that a resumed run draws
/// the same numbers the uninterrupted one would have.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RngState {
    /// The 32-byte key, as 64 hex digits.
    pub key: String,
    /// The stream number.
    pub stream: u64,
    /// Words of the stream consumed so far (a `u128`, in decimal: JSON numbers stop at 2^53).
    pub word_pos: String,
}

impl RngState {
    /// The state of `rng`.
    pub fn of(rng: &FarlRng) -> Self {
        let key: String = rng.get_seed().iter().map(|b| format!("{b:02x}")).collect();
        Self {
            key,
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    /// The generator at this state, or `None` for a malformed key or position.
    pub fn restore(&self) -> Option<FarlRng> {
        if self.key.len() != 64 || !self.key.is_ascii() {
            return None;
        }
        let mut key = [0u8; 32];
        for (i, b) in key.iter_mut().enumerate() {
            *b = u8::from_str_radix(&self.key[2 * i..2 * i + 2], 16).ok()?;
        }
        let mut rng = FarlRng::from_seed(key);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos.parse().ok()?);
        Some(rng)
    }
}

/// Derives an independent child seed (e.g. env `i` of a `VecEnv`, episode `k`), via SplitMix64
/// so nearby inputs give unrelated outputs.
pub fn derive_seed(seed: u64, stream: u64) -> u64 {
    let mut z = seed
        ^ stream
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(0x6A09_E667_F3BC_C909);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed streams of farl's pipeline, by name: every seed a bench cell, a `farl finetune` run or
/// a `farl pretrain` derives comes from one of these, so the CLI and the bench derive the same
/// seeds. A stream's number is its index under its parent seed (each group below names its
/// parent); numbers repeat across parents, never within one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Stream {
    // Under a data seed (`farl bench --data-seed`, `farl finetune --data-seed`).
    /// Demonstration collection of a bench task.
    Demos,
    /// A bench task's pre-training.
    Pretrain,

    // Under the demos seed.
    /// The task demonstrations.
    TaskDemos,
    /// The recovery demonstrations.
    RecoveryDemos,

    // Under a run seed, `Stream::run_seed(data_seed, run)`.
    /// The experiment: its envs, learner and shield ([`Stream::EnvBuild`] and after).
    Experiment,
    /// The episodes of every evaluation of a run's policy: before fine-tuning, the periodic
    /// ones during it and after it. The same episodes each time (common random numbers), so a
    /// difference between two evaluations is the policy's, not the layouts'.
    Evaluation,
    /// Action sampling of the online loop.
    Online,

    // Under an experiment seed.
    /// Building the envs.
    EnvBuild,
    /// The episode seeds of the vectorised env.
    VecEnv,
    /// The online learner.
    Learner,
    /// The shield's critic.
    Critic,
    /// The shield's recovery policy.
    Recovery,

    // Under a pre-training seed.
    /// The task policy's offline learner.
    TaskPolicy,
    /// The `learned` recovery policy.
    RecoveryPolicy,
    /// Failure data collected with the pre-trained task policy.
    FailureData,
    /// Initialisation of the world model (member 0; member k derives from it).
    WorldModelInit,
    /// Batch sampling of the world model's training.
    WorldModelSampling,
    /// Evaluation of the pre-trained task policy.
    PolicyEval,
    /// Initialisation of the `q-safe` critic.
    QSafeInit,
    /// Batch sampling of the `q-safe` critic's training.
    QSafeSampling,
    /// Real episodes that pick the task policy among its candidates.
    HandoverEval,
    /// Bootstrap of a critic's held-out ROC-AUC interval.
    HeldoutBootstrap,
    /// Failure data collected afresh only to judge the critics.
    FreshFailureData,
    /// Bootstrap of a critic's ROC-AUC interval on that data.
    FreshBootstrap,
    /// A plugin's own stream under the pre-training seed, by its registry name (for components
    /// without a stream of their own above).
    Component(&'static str),
}

impl Stream {
    /// The stream's index under its parent.
    pub fn id(self) -> u64 {
        use Stream::*;
        match self {
            Demos | TaskDemos => 0,
            Pretrain | WorldModelSampling => 5,
            RecoveryDemos | Experiment | EnvBuild | TaskPolicy => 1,
            Evaluation | VecEnv | RecoveryPolicy => 2,
            Learner | FailureData => 3,
            Online | Critic | WorldModelInit => 4,
            Recovery => 5,
            PolicyEval => 7,
            QSafeInit => 8,
            QSafeSampling => 9,
            HandoverEval => 11,
            HeldoutBootstrap => 12,
            FreshFailureData => 13,
            FreshBootstrap => 14,
            // FNV-1a of the name with the top bit set, clear of the small indices above.
            Component(name) => {
                let hash = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
                    (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
                });
                hash | (1 << 63)
            }
        }
    }

    /// This stream's seed under `parent`.
    pub fn of(self, parent: u64) -> u64 {
        derive_seed(parent, self.id())
    }

    /// The seed of run `run` of a data seed (`farl bench`'s `seed-<run>`, `farl finetune --seed`):
    /// the parent of [`Stream::Experiment`], the evaluations and [`Stream::Online`].
    pub fn run_seed(data_seed: u64, run: u64) -> u64 {
        derive_seed(data_seed, run)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn a_restored_rng_continues_the_stream() {
        let mut rng = rng_from_seed(42);
        let _: Vec<f32> = (0..37).map(|_| rng.gen()).collect();
        let state: RngState =
            serde_json::from_str(&serde_json::to_string(&RngState::of(&rng)).unwrap()).unwrap();
        let mut back = state.restore().unwrap();
        let a: Vec<u64> = (0..100).map(|_| rng.gen()).collect();
        let b: Vec<u64> = (0..100).map(|_| back.gen()).collect();
        assert_eq!(a, b);
        let bad = RngState {
            key: "zz".repeat(32),
            ..state.clone()
        };
        assert!(bad.restore().is_none());
        let short = RngState {
            key: "ab".into(),
            ..state
        };
        assert!(short.restore().is_none());
    }

    #[test]
    fn same_seed_same_stream_and_children_differ() {
        let a: Vec<u32> = (0..4)
            .map(|_| 0)
            .scan(rng_from_seed(7), |r, _: u32| Some(r.gen()))
            .collect();
        let b: Vec<u32> = (0..4)
            .map(|_| 0)
            .scan(rng_from_seed(7), |r, _: u32| Some(r.gen()))
            .collect();
        assert_eq!(a, b);
        assert_ne!(derive_seed(7, 0), derive_seed(7, 1));
        assert_ne!(derive_seed(7, 0), derive_seed(8, 0));
    }

    #[test]
    fn streams_under_one_parent_never_share_an_index() {
        use Stream::*;
        let groups: [&[Stream]; 5] = [
            &[Demos, Pretrain],
            &[TaskDemos, RecoveryDemos],
            &[Experiment, Evaluation, Online],
            &[EnvBuild, VecEnv, Learner, Critic, Recovery],
            &[
                TaskPolicy,
                RecoveryPolicy,
                FailureData,
                WorldModelInit,
                WorldModelSampling,
                PolicyEval,
                QSafeInit,
                QSafeSampling,
                HandoverEval,
                HeldoutBootstrap,
                FreshFailureData,
                FreshBootstrap,
                Component("world-model"),
                Component("q-safe"),
            ],
        ];
        for group in groups {
            let mut ids: Vec<u64> = group.iter().map(|s| s.id()).collect();
            ids.sort_unstable();
            ids.dedup();
            assert_eq!(ids.len(), group.len(), "{group:?}");
        }
        assert_eq!(Stream::Online.of(9), derive_seed(9, 4));
    }
}
