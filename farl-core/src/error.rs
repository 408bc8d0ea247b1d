//! The one error type of farl's traits. Library crates wrap their own typed errors into it at the
//! trait boundary so a binary can report any component's failure uniformly.

use std::path::PathBuf;

use crate::dataset::DatasetError;
use crate::registry::PluginKind;
use crate::robot::RobotError;

/// Result alias used across farl's public traits.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything a farl component can report. Variants name *what* was wrong so a user can fix it.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A registry lookup for a name nobody registered.
    #[error(
        "unknown {kind} `{name}`; registered {kind}s: {}",
        list_or_none(available)
    )]
    UnknownPlugin {
        /// Which collection was searched.
        kind: PluginKind,
        /// The name that was asked for.
        name: String,
        /// Every name registered for that kind, sorted.
        available: Vec<String>,
    },
    /// A config file or plugin section that does not parse or has unknown keys.
    #[error("invalid config for {context}: {message}")]
    Config {
        /// What was being configured (a file, or `critic \`world-model\``).
        context: String,
        /// The parser's message, which names the offending key.
        message: String,
    },
    /// An action that must not reach a simulator or a robot (NaN, infinite, wrong length).
    #[error("invalid action for {env}: {reason}")]
    InvalidAction {
        /// The env or robot that refused it.
        env: String,
        /// Why it was refused.
        reason: String,
    },
    /// A buffer or batch whose size disagrees with the spec.
    #[error("dimension mismatch in {what}: expected {expected}, got {got}")]
    DimMismatch {
        /// Which buffer.
        what: String,
        /// Size required by the spec.
        expected: usize,
        /// Size supplied.
        got: usize,
    },
    /// A snapshot restored into an env of another kind.
    #[error("snapshot of `{snapshot}` cannot be restored into `{env}`")]
    SnapshotMismatch {
        /// Env that produced the snapshot.
        snapshot: String,
        /// Env asked to restore it.
        env: String,
    },
    /// The operation is not available for this implementation (e.g. snapshot of a real robot).
    #[error("{component} does not support {operation}")]
    Unsupported {
        /// Which component.
        component: String,
        /// What was asked of it.
        operation: String,
    },
    /// An artifact (dataset, pre-training, run file) recorded under another version of its
    /// benchmark than this build's: its numbers are not comparable, so it is refused.
    #[error(
        "{}: {benchmark} version {found}, this build is version {expected}; {remedy}",
        path.display()
    )]
    BenchmarkVersion {
        /// The file refused.
        path: PathBuf,
        /// Which benchmark (`FailureBench`).
        benchmark: String,
        /// The version the file was recorded under (1 where it records none).
        found: u32,
        /// The version this build implements.
        expected: u32,
        /// What to do instead, e.g. "re-collect with `farl collect`".
        remedy: String,
    },
    /// Dataset storage errors (truncated, corrupt or foreign MCAP files...).
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// Robot errors (reflexes, network, protocol...).
    #[error(transparent)]
    Robot(#[from] RobotError),
    /// File-system errors, with the path involved.
    #[error("I/O error on {}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// An error from a component's own typed error, kept as its source.
    #[error("{component}: {source}")]
    Component {
        /// Which component failed (e.g. `world-model`).
        component: String,
        /// The component's own error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

impl Error {
    /// Wraps a component's typed error.
    pub fn component(
        component: impl Into<String>,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        Error::Component {
            component: component.into(),
            source: Box::new(source),
        }
    }

    /// An I/O error with its path.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}

fn list_or_none(names: &[String]) -> String {
    if names.is_empty() {
        "(none)".to_string()
    } else {
        names.join(", ")
    }
}
