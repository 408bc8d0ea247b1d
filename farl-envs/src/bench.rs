//! Physics throughput (`farl env bench`): control steps per second of one env on one thread,
//! driven by the noisy scripted expert so that contacts happen as in training (policy time and
//! resets included).

use std::time::Instant;

use farl_core::rng::rng_from_seed;
use farl_core::{ActMode, Env, Result};
use serde::{Deserialize, Serialize};

use crate::env::{FailureBench, TaskConfig};
use crate::rollout::episode_seed;
use crate::scripted::{self, add_noise};
use crate::tasks::Task;

/// `{"task","steps","steps_per_sec"}`, what `farl env bench --json` prints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BenchResult {
    /// Task name.
    pub task: String,
    /// Control steps run.
    pub steps: usize,
    /// Control steps per second.
    pub steps_per_sec: f64,
}

/// Runs `steps` control steps of `task`.
pub fn bench(task: Task, steps: usize, seed: u64) -> Result<BenchResult> {
    let mut env = FailureBench::new(task, TaskConfig::default());
    let expert = scripted::expert(task);
    let mut obs = vec![0.0; env.spec().obs_dim];
    let mut next = obs.clone();
    let mut act = vec![0.0; env.spec().act_dim];
    let mut rng = rng_from_seed(seed);
    let mut episode = 0;
    env.reset(episode_seed(seed, episode), &mut obs)?;
    let start = Instant::now();
    for _ in 0..steps {
        expert.act(&obs, ActMode::Mean, &mut rng, &mut act)?;
        add_noise(&mut act, 0.3, &mut rng);
        let r = env.step(&act, &mut next)?;
        std::mem::swap(&mut obs, &mut next);
        if r.done() {
            episode += 1;
            env.reset(episode_seed(seed, episode), &mut obs)?;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    Ok(BenchResult {
        task: task.name().to_string(),
        steps,
        steps_per_sec: steps as f64 / secs.max(1e-9),
    })
}
