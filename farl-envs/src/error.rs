//! Typed errors of farl-envs, converted to `farl_core::Error` at trait boundaries.

/// What can go wrong in FailureBench.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// A task name nobody defined.
    #[error("unknown FailureBench task `{name}`; tasks: {available}")]
    UnknownTask {
        /// The name asked for.
        name: String,
        /// The names that exist.
        available: String,
    },
    /// `step` before the first `reset`, or after the episode ended.
    #[error("{task}: {what}")]
    EpisodeState {
        /// The task.
        task: String,
        /// What was wrong.
        what: &'static str,
    },
    /// A policy name with no scripted implementation.
    #[error("unknown scripted policy `{0}` (expected expert, recovery, careless or random)")]
    UnknownPolicy(String),
    /// Demonstration collection found nothing to collect.
    #[error("{0}")]
    Collection(String),
    /// A task name registered more than once.
    #[error("FailureBench task `{0}` is registered more than once")]
    DuplicateTask(String),
    /// The scripted expert of a task could not be run for its reference return.
    #[error("{task}: the scripted expert's reference return failed: {detail}")]
    Reference {
        /// The task.
        task: String,
        /// What went wrong.
        detail: String,
    },
    /// Rendering the PNG failed.
    #[error("rendering {path} failed: {detail}")]
    Render {
        /// Output file.
        path: String,
        /// The drawing backend's message.
        detail: String,
    },
}

impl From<EnvError> for farl_core::Error {
    fn from(e: EnvError) -> Self {
        farl_core::Error::component("farl-envs", e)
    }
}
