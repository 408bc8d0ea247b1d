//! Normalised return (paper §Experiments): 100 × raw return / the scripted expert's mean return
//! on a fixed seed set, so every crate reports the same numbers. The reference is computed once
//! per task and process, deterministically.

use std::sync::OnceLock;

use crate::env::{FailureBench, TaskConfig};
use crate::rollout::evaluate;
use crate::scripted;
use crate::tasks::Task;

/// Episodes of the expert reference.
pub const REFERENCE_EPISODES: usize = 20;
/// Base seed of the expert reference episodes (see [`crate::rollout::episode_seed`]).
pub const REFERENCE_SEED: u64 = 0;

static REFERENCES: [OnceLock<f64>; 7] = [const { OnceLock::new() }; 7];

fn index(task: Task) -> usize {
    Task::ALL
        .iter()
        .position(|t| *t == task)
        .expect("every task is in ALL")
}

/// Mean return of the scripted expert (no noise, default config) over the reference episodes.
pub fn expert_reference_return(task: Task) -> f64 {
    *REFERENCES[index(task)].get_or_init(|| {
        let mut env = FailureBench::new(task, TaskConfig::default());
        let expert = scripted::expert(task);
        evaluate(
            &mut env,
            expert.as_ref(),
            0.0,
            REFERENCE_EPISODES,
            REFERENCE_SEED,
        )
        .expect("the scripted expert runs on its own task")
        .mean_return
    })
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
