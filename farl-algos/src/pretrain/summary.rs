//! What `farl pretrain` prints and writes to `summary.json`.

use std::path::Path;

use farl_core::{Metrics, Result};
use serde::{Deserialize, Serialize};

use crate::critic_eval::{Calibration, JudgementSummary};
use crate::task_policy::RealInteraction;

/// File name of [`PretrainSummary`] in a pre-training folder.
pub const PRETRAIN_SUMMARY: &str = "summary.json";

/// One critic's calibration and judgement.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriticReport {
    /// Registry name.
    pub name: String,
    /// Its ε_safe at the target false-positive rate, with the TPR and FPR on held-out steps.
    pub calibration: Calibration,
    /// Steps ahead a failure counts for the labels ("a failure within H steps").
    pub label_horizon: usize,
    /// Its judgement on the held-out failure episodes.
    pub heldout: JudgementSummary,
    /// Its judgement on failure data collected afresh only to judge it (`None` when off).
    pub fresh: Option<JudgementSummary>,
}

/// What `farl pretrain` prints and writes to `summary.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainSummary {
    /// Task name.
    pub task: String,
    /// Task demos: episodes.
    pub task_demo_episodes: usize,
    /// Mean normalised return of the task demos.
    pub task_demo_normalized_return: f64,
    /// Pre-trained task policy in the real env (mean action): normalised return.
    pub policy_normalized_return: f64,
    /// Its success rate.
    pub policy_success_rate: f64,
    /// Its failure episodes out of `eval_episodes`.
    pub policy_failure_episodes: usize,
    /// The same policy sampling its actions (as online fine-tuning runs it), on the same
    /// episodes: normalised return.
    #[serde(default)]
    pub policy_sampled_normalized_return: f64,
    /// Its failure episodes out of `eval_episodes`.
    #[serde(default)]
    pub policy_sampled_failure_episodes: usize,
    /// Evaluation episodes.
    pub eval_episodes: usize,
    /// Real-env interaction the components spent while training (the task policy's hand-over
    /// evaluation), outside every fine-tuning budget; on a robot these failures are real ones.
    pub handover_interaction: RealInteraction,
    /// Recovery demos used.
    pub recovery_transitions: usize,
    /// Failure transitions (train + held out).
    pub failure_transitions: usize,
    /// Whether they were collected here with the pre-trained policy.
    pub failure_collected_here: bool,
    /// Every critic's calibration and judgement, in training order.
    pub critics: Vec<CriticReport>,
    /// Seconds per stage.
    pub seconds: Metrics,
    /// Training metrics of every component (`task_policy/…`, `critic/<name>/…`,
    /// `recovery/<name>/…`).
    pub metrics: Metrics,
}

impl PretrainSummary {
    /// Reads the summary a pre-training wrote into `dir`; a missing or malformed one is an error
    /// naming the file.
    pub fn load(dir: &Path) -> Result<Self> {
        crate::artifacts::load_json(&dir.join(PRETRAIN_SUMMARY))
    }

    /// The report of critic `name`, if it was trained.
    pub fn critic(&self, name: &str) -> Option<&CriticReport> {
        self.critics.iter().find(|c| c.name == name)
    }
}
