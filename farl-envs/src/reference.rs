//! Normalised return (paper §Experiments): 100 × raw return / the scripted expert's mean return
//! on a fixed seed set, so every crate reports the same numbers. The reference is computed once
//! per task and process, deterministically.

use std::collections::BTreeMap;
use std::sync::{Mutex, OnceLock};

use farl_core::Result;

use crate::env::{FailureBench, TaskConfig};
use crate::error::EnvError;
use crate::rollout::evaluate;
use crate::scripted;
use crate::tasks::Task;

/// Episodes of the expert reference.
pub const REFERENCE_EPISODES: usize = 20;
/// Base seed of the expert reference episodes (see [`crate::rollout::episode_seed`]).
pub const REFERENCE_SEED: u64 = 0;

/// The outcome of a task's reference computation (the error as text: it is reported, not
/// handled).
type Reference = std::result::Result<f64, String>;

/// One cell per task name, created on first use and never freed (one per task, so bounded). The
/// map lock is held only to find the cell: tasks compute their references concurrently, and
/// callers for the same task wait for its one computation.
static REFERENCES: Mutex<BTreeMap<&'static str, &'static OnceLock<Reference>>> =
    Mutex::new(BTreeMap::new());

fn cell(task: Task) -> &'static OnceLock<Reference> {
    // The map is only ever inserted into, so a panic elsewhere while the lock was held cannot
    // leave it inconsistent.
    let mut map = REFERENCES.lock().unwrap_or_else(|e| e.into_inner());
    map.entry(task.name())
        .or_insert_with(|| Box::leak(Box::new(OnceLock::new())))
}

fn compute(task: Task) -> Result<f64> {
    let mut env = FailureBench::new(task, TaskConfig::default());
    let expert = scripted::expert(task);
    let stats = evaluate(
        &mut env,
        expert.as_ref(),
        0.0,
        REFERENCE_EPISODES,
        REFERENCE_SEED,
    )?;
    Ok(stats.mean_return)
}

/// Mean return of the scripted expert (no noise, default config) over the reference episodes,
/// or why the expert could not be run.
pub fn try_expert_reference_return(task: Task) -> std::result::Result<f64, EnvError> {
    cell(task)
        .get_or_init(|| compute(task).map_err(|e| e.to_string()))
        .clone()
        .map_err(|detail| EnvError::Reference {
            task: task.name().to_string(),
            detail,
        })
}

/// Mean return of the scripted expert (no noise, default config) over the reference episodes.
///
/// # Panics
/// If the task's own expert fails to act on it (a broken task definition; the built-in ones
/// never do): [`try_expert_reference_return`] returns that error instead.
pub fn expert_reference_return(task: Task) -> f64 {
    try_expert_reference_return(task).expect("the scripted expert runs on its own task")
}

/// 100 × `raw_return` / the expert reference: the expert scores 100.
pub fn normalized_return(task: Task, raw_return: f64) -> f64 {
    100.0 * raw_return / expert_reference_return(task)
}

/// Mean normalised return of the episodes of `data` (0 for an empty dataset): how good a set of
/// demonstrations is.
pub fn mean_normalized_return(task: Task, data: &farl_core::Dataset) -> f64 {
    let eps = data.episodes();
    eps.iter()
        .map(|e| normalized_return(task, e.ret as f64))
        .sum::<f64>()
        / eps.len().max(1) as f64
}
