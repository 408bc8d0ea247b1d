//! Offline training of plugins: the datasets of the offline phase ([`OfflineData`]) and what a
//! trainable component's `fit` is given ([`FitContext`]): the data, the pre-trained task policy,
//! the named seed streams, a progress sink, the artifact folder and a way to make the task env.
//!
//! `farl pretrain` trains every component through this one door, so a critic or recovery
//! registered in another crate is trained, calibrated and saved like the built-in ones.

use std::path::Path;

use crate::dataset::{Dataset, ObsNormalizer};
use crate::env::EnvSpec;
use crate::error::{Error, Result};
use crate::factory::EnvFactory;
use crate::policy::Policy;
use crate::registry::PluginKind;
use crate::rng::Stream;

/// The datasets of the offline phase, split by what they are for.
#[derive(Clone, Debug)]
pub struct OfflineData {
    /// Task demonstrations.
    pub task: Dataset,
    /// Recovery demonstrations (the episodes that avoided the failure).
    pub recovery: Dataset,
    /// Failure demonstrations to train on (empty while the task policy trains: failure data is
    /// collected with the pre-trained task policy).
    pub failure_train: Dataset,
    /// Failure episodes held out for calibration and judging (empty as `failure_train`).
    pub failure_heldout: Dataset,
    /// Task demos followed by the training failure demos: what safety critics learn from.
    pub critic_training: Dataset,
    /// Observation statistics of the task and recovery demos; every network normalises with them.
    pub normalizer: ObsNormalizer,
}

/// Another component a component needs trained (and saved in the artifact folder) before it
/// can fit or act, e.g. MPPI plans with the `world-model` critic's models.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct Requirement {
    /// Which plugin collection.
    pub kind: PluginKind,
    /// Its registry name.
    pub name: String,
}

impl Requirement {
    /// The critic registered as `name`.
    pub fn critic(name: impl Into<String>) -> Self {
        Self {
            kind: PluginKind::Critic,
            name: name.into(),
        }
    }
}

/// What a trainable component's `fit` is given.
pub struct FitContext<'a> {
    /// The task env's spec (sizes, action bounds, name).
    pub spec: &'a EnvSpec,
    /// The offline datasets.
    pub data: &'a OfflineData,
    /// The pre-trained task policy (`None` while the task policy itself trains).
    pub task_policy: Option<&'a dyn Policy>,
    /// The pre-training's master seed; components take their seeds from [`FitContext::seed`].
    pub seed: u64,
    /// The folder the component saves into, and reads the components it requires from.
    pub artifacts: &'a Path,
    /// Makes the task env, for components that evaluate in it (each episode there is real
    /// interaction: report it under the [`INTERACTION_EPISODES`] metrics).
    pub env: &'a dyn EnvFactory,
    /// Progress lines for the user.
    pub log: &'a mut dyn FnMut(&str),
}

/// Metric a component reports when its `fit` ran episodes in the task env (real interaction,
/// outside every fine-tuning budget): how many.
pub const INTERACTION_EPISODES: &str = "interaction/episodes";
/// Env steps of that interaction.
pub const INTERACTION_STEPS: &str = "interaction/steps";
/// Episodes of that interaction with a failure.
pub const INTERACTION_FAILURE_EPISODES: &str = "interaction/failure_episodes";

impl<'a> FitContext<'a> {
    /// The seed of `stream` under the pre-training seed.
    pub fn seed(&self, stream: Stream) -> u64 {
        stream.of(self.seed)
    }

    /// The pre-trained task policy, or an error naming the component that needs it.
    pub fn require_task_policy(&self, component: &str) -> Result<&'a dyn Policy> {
        self.task_policy.ok_or_else(|| Error::Config {
            context: component.to_string(),
            message: "needs the pre-trained task policy to fit (train the task policy first)"
                .into(),
        })
    }

    /// Writes one progress line.
    pub fn log(&mut self, line: &str) {
        (self.log)(line)
    }
}
