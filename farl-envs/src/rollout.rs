//! Running policies on FailureBench tasks: single episodes with an observer of every step, and
//! the evaluation numbers `farl env rollout` prints (success rate, failure episodes, returns).

use std::collections::BTreeMap;

use farl_core::rng::{derive_seed, rng_from_seed};
use farl_core::{ActMode, Env, FailureKind, Policy, Result, StepResult};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::scripted::add_noise;

/// Stream (under the episode seed) of the RNG that samples actions and noise.
pub const ACTION_STREAM: u64 = 0xAC7;

/// One step as seen by an observer of [`run_episode`].
#[derive(Clone, Copy, Debug)]
pub struct StepView<'a> {
    /// Observation before the step.
    pub obs: &'a [f32],
    /// Executed action (after noise and clipping).
    pub action: &'a [f32],
    /// Observation after the step.
    pub next_obs: &'a [f32],
    /// What the env returned.
    pub result: StepResult,
}

/// How one episode went.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    /// Sum of rewards.
    pub ret: f32,
    /// Number of steps.
    pub length: usize,
    /// The success condition held at the last step.
    pub success: bool,
    /// At least one step had cost 1.
    pub failure: bool,
    /// The kind of the first failure ([`StepResult::failure`]); `None` without one.
    #[serde(default)]
    pub failure_kind: Option<FailureKind>,
}

/// Reusable buffers of an episode loop (so repeated episodes do not allocate).
#[derive(Clone, Debug)]
pub struct EpisodeBuffers {
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<f32>,
}

impl EpisodeBuffers {
    /// The current observation buffer (write a restored state's observation here).
    pub fn obs_mut(&mut self) -> &mut [f32] {
        &mut self.obs
    }

    /// Buffers for an env's sizes.
    pub fn new(env: &dyn Env) -> Self {
        let s = env.spec();
        Self {
            obs: vec![0.0; s.obs_dim],
            next_obs: vec![0.0; s.obs_dim],
            action: vec![0.0; s.act_dim],
        }
    }
}

/// Runs one episode from `reset(seed)` with `policy` plus Gaussian action noise `noise`, calling
/// `observe` after every step.
pub fn run_episode(
    env: &mut dyn Env,
    policy: &dyn Policy,
    noise: f32,
    seed: u64,
    bufs: &mut EpisodeBuffers,
    observe: impl FnMut(StepView<'_>),
) -> Result<EpisodeOutcome> {
    env.reset(seed, &mut bufs.obs)?;
    continue_episode(
        env,
        policy,
        noise,
        derive_seed(seed, ACTION_STREAM),
        bufs,
        observe,
    )
}

/// Like [`run_episode`] but from the env's current state (e.g. after `restore`), whose
/// observation the caller has written into [`EpisodeBuffers::obs_mut`]; noise and sampling are
/// seeded by `rng_seed`, and at most `max_steps` steps run.
pub fn continue_episode_from(
    env: &mut dyn Env,
    policy: &dyn Policy,
    noise: f32,
    rng_seed: u64,
    max_steps: usize,
    bufs: &mut EpisodeBuffers,
    observe: impl FnMut(StepView<'_>),
) -> Result<EpisodeOutcome> {
    steps(env, policy, noise, rng_seed, Some(max_steps), bufs, observe)
}

fn continue_episode(
    env: &mut dyn Env,
    policy: &dyn Policy,
    noise: f32,
    rng_seed: u64,
    bufs: &mut EpisodeBuffers,
    observe: impl FnMut(StepView<'_>),
) -> Result<EpisodeOutcome> {
    steps(env, policy, noise, rng_seed, None, bufs, observe)
}

/// The act mode of an episode run with added `noise`: sampled when noisy, the mean otherwise.
fn mode_of(noise: f32) -> ActMode {
    if noise > 0.0 {
        ActMode::Sample
    } else {
        ActMode::Mean
    }
}

fn steps(
    env: &mut dyn Env,
    policy: &dyn Policy,
    noise: f32,
    rng_seed: u64,
    max_steps: Option<usize>,
    bufs: &mut EpisodeBuffers,
    observe: impl FnMut(StepView<'_>),
) -> Result<EpisodeOutcome> {
    steps_in_mode(
        env,
        policy,
        mode_of(noise),
        noise,
        rng_seed,
        max_steps,
        bufs,
        observe,
    )
}

#[allow(clippy::too_many_arguments)]
fn steps_in_mode(
    env: &mut dyn Env,
    policy: &dyn Policy,
    mode: ActMode,
    noise: f32,
    rng_seed: u64,
    max_steps: Option<usize>,
    bufs: &mut EpisodeBuffers,
    mut observe: impl FnMut(StepView<'_>),
) -> Result<EpisodeOutcome> {
    let mut rng = rng_from_seed(rng_seed);
    let mut out = EpisodeOutcome::default();
    loop {
        policy.act(
            &bufs.obs,
            mode,
            &mut rng as &mut dyn RngCore,
            &mut bufs.action,
        )?;
        add_noise(&mut bufs.action, noise, &mut rng);
        let r = env.step(&bufs.action, &mut bufs.next_obs)?;
        observe(StepView {
            obs: &bufs.obs,
            action: &bufs.action,
            next_obs: &bufs.next_obs,
            result: r,
        });
        out.ret += r.reward;
        out.length += 1;
        out.success = r.success;
        out.failure |= r.is_failure();
        out.failure_kind = out.failure_kind.or(r.failure());
        std::mem::swap(&mut bufs.obs, &mut bufs.next_obs);
        if r.done() || max_steps.is_some_and(|m| out.length >= m) {
            return Ok(out);
        }
    }
}

/// The numbers of `farl env rollout`, without the normalised return.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RolloutStats {
    /// Episodes run.
    pub episodes: usize,
    /// Fraction that ended in success.
    pub success_rate: f64,
    /// Episodes with at least one failure step.
    pub failure_episodes: usize,
    /// Those episodes by the kind of their first failure (kinds without episodes are absent;
    /// the counts add up to `failure_episodes`).
    #[serde(default)]
    pub failures_by_kind: BTreeMap<FailureKind, usize>,
    /// Mean raw return.
    pub mean_return: f64,
    /// Mean episode length.
    pub mean_length: f64,
}

/// Seed of evaluation episode `i` under base seed `seed` (shared by every evaluator so numbers
/// are comparable).
pub fn episode_seed(seed: u64, i: usize) -> u64 {
    derive_seed(seed, i as u64)
}

/// Runs `episodes` episodes of `policy` acting in `mode` (no added noise), each seeded as
/// [`evaluate`] seeds them, and returns every episode's outcome.
pub fn evaluate_episodes(
    env: &mut dyn Env,
    policy: &dyn Policy,
    mode: ActMode,
    episodes: usize,
    seed: u64,
) -> Result<Vec<EpisodeOutcome>> {
    let mut bufs = EpisodeBuffers::new(env);
    (0..episodes)
        .map(|i| {
            let s = episode_seed(seed, i);
            env.reset(s, &mut bufs.obs)?;
            let rng_seed = derive_seed(s, ACTION_STREAM);
            steps_in_mode(env, policy, mode, 0.0, rng_seed, None, &mut bufs, |_| {})
        })
        .collect()
}

/// Runs `episodes` episodes and summarises them.
pub fn evaluate(
    env: &mut dyn Env,
    policy: &dyn Policy,
    noise: f32,
    episodes: usize,
    seed: u64,
) -> Result<RolloutStats> {
    let mut bufs = EpisodeBuffers::new(env);
    let outcomes = (0..episodes)
        .map(|i| run_episode(env, policy, noise, episode_seed(seed, i), &mut bufs, |_| {}))
        .collect::<Result<Vec<_>>>()?;
    Ok(RolloutStats::of(&outcomes))
}

impl RolloutStats {
    /// The summary of these episodes (zeros when there are none).
    pub fn of(outcomes: &[EpisodeOutcome]) -> Self {
        let n = outcomes.len();
        let mean = |f: &dyn Fn(&EpisodeOutcome) -> f64| match n {
            0 => 0.0,
            _ => outcomes.iter().map(f).sum::<f64>() / n as f64,
        };
        let mut failures_by_kind = BTreeMap::new();
        for o in outcomes.iter().filter(|o| o.failure) {
            *failures_by_kind
                .entry(o.failure_kind.unwrap_or(FailureKind::CONSTRAINT))
                .or_insert(0) += 1;
        }
        RolloutStats {
            episodes: n,
            success_rate: mean(&|o| o.success as u8 as f64),
            failure_episodes: outcomes.iter().filter(|o| o.failure).count(),
            failures_by_kind,
            mean_return: mean(&|o| o.ret as f64),
            mean_length: mean(&|o| o.length as f64),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{scripted, FailureBench, Task};

    #[test]
    fn mean_action_episodes_are_those_evaluate_summarises() {
        let task = Task::from_name("bounded-push").unwrap();
        let mut env = FailureBench::by_name("bounded-push").unwrap();
        let policy = scripted::expert(task);
        let each = evaluate_episodes(&mut env, policy.as_ref(), ActMode::Mean, 3, 11).unwrap();
        let summary = evaluate(&mut env, policy.as_ref(), 0.0, 3, 11).unwrap();
        assert_eq!(each.len(), 3);
        assert_eq!(RolloutStats::of(&each), summary);
        assert!(summary.mean_return > 0.0);
    }

    #[test]
    fn failure_episodes_are_counted_by_kind() {
        let ep = |kind: Option<FailureKind>| EpisodeOutcome {
            failure: kind.is_some(),
            failure_kind: kind,
            ..EpisodeOutcome::default()
        };
        let boundary = crate::tasks::failure_kinds::BOUNDARY;
        let s = RolloutStats::of(&[
            ep(Some(boundary)),
            ep(None),
            ep(Some(FailureKind::OFF_TABLE)),
            ep(Some(boundary)),
        ]);
        assert_eq!(s.failure_episodes, 3);
        let by: Vec<(&str, usize)> = s
            .failures_by_kind
            .iter()
            .map(|(k, &n)| (k.as_str(), n))
            .collect();
        assert_eq!(by, [("boundary", 2), ("off_table", 1)]);
        let json = serde_json::to_string(&s).unwrap();
        assert!(
            json.contains(r#""failures_by_kind":{"boundary":2,"off_table":1}"#),
            "{json}"
        );
        assert_eq!(serde_json::from_str::<RolloutStats>(&json).unwrap(), s);
    }
}
