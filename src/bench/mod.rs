//! `farl bench`: the paper's experiments end to end.
//!
//! - [`results`]: one run file per task × method × seed and their aggregation into `results.json`;
//! - [`report`]: `report.md` with the paper's three tables;
//! - [`plots`]: PNG figures (bar charts like the paper's, learning curves with a band over seeds);
//! - [`slurm`]: a job-array script that runs every cell on a cluster, then aggregates;
//! - [`stages`]: the real stage table on FailureBench (farl-envs, farl-algos);
//! - [`pipeline`]: the resumable, parallel orchestration of the stages (collect → pretrain →
//!   fine-tune → evaluate) behind a small [`pipeline::Stages`] table.

pub mod pipeline;
pub mod plots;
pub mod report;
pub mod results;
pub mod slurm;
pub mod stages;

use std::path::{Path, PathBuf};

pub use pipeline::{Plan, Profile, ProfileSettings, Stages};
pub use results::{MethodResults, Results, RunResult, Stats};

/// Errors of the benchmark runner and its reports.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// File-system or other farl-core errors.
    #[error(transparent)]
    Core(#[from] farl_core::Error),
    /// A JSON file that does not parse as what it should hold.
    #[error("{}: not a valid farl bench file: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's message (names the field).
        #[source]
        source: serde_json::Error,
    },
    /// A run file whose values break an invariant.
    #[error("invalid run result {origin}: {reason}")]
    InvalidRun {
        /// Which file (or other source).
        origin: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Two runs claim the same task, method and seed.
    #[error("two results for task `{task}`, method `{method}`, seed {seed}")]
    DuplicateRun {
        /// Task.
        task: String,
        /// Method.
        method: String,
        /// Seed.
        seed: u64,
    },
    /// A folder with no `runs/` below it.
    #[error("no runs in {}: expected run files at runs/<task>/<method>/seed-<k>/result.json", dir.display())]
    NoRuns {
        /// The folder searched.
        dir: PathBuf,
    },
    /// A name the benchmark does not know.
    #[error("unknown {what} `{name}`; known: {}", known.join(", "))]
    Unknown {
        /// `task`, `method` or `profile`.
        what: &'static str,
        /// The name given.
        name: String,
        /// The names that exist.
        known: Vec<String>,
    },
    /// A bench folder started with other settings than the ones given now.
    #[error("{} was started with {key} = {was}, now {now}; resume with the same settings or use another --out", dir.display())]
    SettingsChanged {
        /// The bench folder.
        dir: PathBuf,
        /// Which setting differs.
        key: String,
        /// Recorded value.
        was: String,
        /// Value asked for now.
        now: String,
    },
    /// A stage of the pipeline failed.
    #[error("stage {stage} failed: {source}")]
    Stage {
        /// Which stage (`bounded-push/collect-task`, `bounded-push/farl/seed-0`, ...).
        stage: String,
        /// Its error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A figure could not be drawn or saved.
    #[error("figure {}: {message}", path.display())]
    Plot {
        /// The PNG being written.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
}

/// The methods of the paper as the benchmark names them, with their display labels,
/// in the order tables list them.
pub const METHODS: &[(&str, &str)] = &[
    ("farl", "FARL"),
    ("uni-o4", "Uni-O4"),
    ("ppo-lag", "PPO-Lag"),
    ("p3o", "P3O"),
    ("cpo", "CPO"),
    ("rec-rl", "Rec-RL"),
    ("mppi", "MPPI"),
];

/// The four FailureBench simulation tasks, with their display labels.
pub const TASKS: &[(&str, &str)] = &[
    ("bounded-push", "Bounded Push"),
    ("bounded-soccer", "Bounded Soccer"),
    ("fragile-push-wall", "Fragile Push Wall"),
    ("obstructed-push", "Obstructed Push"),
];

/// Display label of a method (the name itself when it is not one of the paper's).
pub fn method_label(name: &str) -> &str {
    METHODS
        .iter()
        .find(|(n, _)| *n == name)
        .map_or(name, |(_, l)| l)
}

/// Display label of a task (the name itself when it is not one of FailureBench's).
pub fn task_label(name: &str) -> &str {
    TASKS
        .iter()
        .find(|(n, _)| *n == name)
        .map_or(name, |(_, l)| l)
}

/// Paths of the files a finished bench folder holds.
#[derive(Clone, Debug)]
pub struct ReportFiles {
    /// `results.json`.
    pub results: PathBuf,
    /// `report.md`.
    pub report: PathBuf,
    /// Every PNG written.
    pub figures: Vec<PathBuf>,
    /// Why the figures could not be drawn (e.g. no font on this machine); the tables and JSON
    /// are written regardless.
    pub figure_error: Option<String>,
}

/// Reads every run file below `dir/runs`, and writes `results.json`, `report.md` and the figures
/// into `dir`. This is `farl bench --aggregate DIR`, and the last stage of every bench run.
pub fn write_report(dir: &Path) -> Result<(Results, ReportFiles), BenchError> {
    let runs = results::read_runs(dir)?;
    let res = Results::aggregate(&runs)?;
    let results_path = dir.join(results::RESULTS_FILE);
    farl_core::io::write_atomic(&results_path, res.to_json().as_bytes())?;
    let (figures, figure_error) = match plots::write_figures(dir, &res, &runs) {
        Ok(f) => (f, None),
        Err(e) => (Vec::new(), Some(e.to_string())),
    };
    let report_path = dir.join(report::REPORT_FILE);
    // The settings a pipeline run recorded (absent when run files were only copied here).
    let settings: Option<serde_json::Value> =
        std::fs::read_to_string(dir.join(pipeline::SETTINGS_FILE))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok());
    let mut text = report::render(&res, &figures, dir, settings.as_ref());
    if let Some(e) = &figure_error {
        text.push_str(&format!("\nFigures were not written: {e}\n"));
    }
    farl_core::io::write_atomic(&report_path, text.as_bytes())?;
    Ok((
        res,
        ReportFiles {
            results: results_path,
            report: report_path,
            figures,
            figure_error,
        },
    ))
}
