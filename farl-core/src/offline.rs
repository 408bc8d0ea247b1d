//! Offline learners: train the task policy from demonstrations before online fine-tuning
//! (FARL uses Uni-O4). `farl pretrain` runs the one its config names, first, so the later
//! stages (failure data, critics that roll the task policy forward) can use its policy.

use std::path::Path;

use crate::error::Result;
use crate::fit::FitContext;
use crate::metrics::Metrics;
use crate::policy::Policy;

/// Trains the task policy offline.
pub trait OfflineLearner: Send {
    /// Trains on `ctx.data.task` (and whatever else it reads). Episodes it runs in the task env
    /// are reported under the `interaction/*` metrics of [`crate::fit`].
    fn fit(&mut self, ctx: &mut FitContext<'_>) -> Result<Metrics>;

    /// The trained task policy: after `fit`, or when built from an artifact folder.
    fn policy(&self) -> Option<&dyn Policy>;

    /// Writes what the online learners start from into `dir` (the policy, and a value function
    /// where it has one), so that building it with `BuildContext::artifacts = dir` restores it.
    fn save(&self, dir: &Path) -> Result<()>;
}
