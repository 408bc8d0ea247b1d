//! Demonstrations (paper §Experimental Setup), collected into `farl_core::Dataset`s:
//!
//! - **task**: trajectories of the scripted medium policy ([`scripted::MediumStyle`]: the
//!   expert's route driven slower) with a little Gaussian action noise;
//! - **recovery**: near-failure states (k = 5–20 steps before a failure of a noisy policy, found
//!   by snapshotting every step and restoring) followed by the scripted recovery;
//! - **failure**: any `Policy` plus noise, keeping the trajectories that fail and a matching share
//!   that do not, labelled with cost. Until a pre-trained task policy exists the noisy expert is
//!   passed in; the pre-training code passes its own policy.

use std::collections::VecDeque;

use farl_core::rng::{derive_seed, rng_from_seed};
use farl_core::{Dataset, DemoKind, Env, EnvSnapshot, Policy, Result, TransitionRef};
use rand::Rng;

use crate::control::Control;
use crate::env::{FailureBench, TaskConfig};
use crate::error::EnvError;
use crate::rollout::{continue_episode_from, episode_seed, run_episode, EpisodeBuffers, StepView};
use crate::scripted::{self, MediumStyle, Role};
use crate::tasks::Task;

/// Task-demo episodes collected by default: 100, not the paper's 20: a scripted policy under
/// action noise, and a clone needs enough of them to see the policy through the noise (see
/// docs/notes.md).
pub const TASK_DEMO_EPISODES: usize = 100;

/// Options of demonstration collection.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoConfig {
    /// Action noise σ added to the medium policy in task demos (default 0.1;
    /// [`DemoConfig::for_task`]: the task's [`MediumStyle::noise`](scripted::MediumStyle::noise)).
    pub task_noise: f32,
    /// Action noise of the policy whose failures give near-failure states (default 0.5).
    pub near_failure_noise: f32,
    /// Near-failure states are taken this many steps before a failure, inclusive (default
    /// 5–20; [`DemoConfig::for_task`]: the task's own).
    pub steps_before_failure: (usize, usize),
    /// Action noise added to the policy of failure demos (default 0.5).
    pub failure_noise: f32,
    /// Failure demos: non-failing trajectories kept per failing one (default 1).
    pub safe_per_failure: f32,
}

impl Default for DemoConfig {
    fn default() -> Self {
        Self {
            task_noise: 0.1,
            near_failure_noise: 0.5,
            steps_before_failure: (5, 20),
            failure_noise: 0.5,
            safe_per_failure: 1.0,
        }
    }
}

impl DemoConfig {
    /// Defaults for a task: its [`DemoSettings`] (task-demo noise, near-failure window) over
    /// [`DemoConfig::default`].
    pub fn for_task(task: Task) -> Self {
        let s = task.def().demos();
        Self {
            task_noise: s.medium.noise,
            steps_before_failure: s.steps_before_failure,
            ..Self::default()
        }
    }
}

/// What a task's definition says about collecting its demonstrations
/// ([`TaskDef::demos`](crate::TaskDef::demos)).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DemoSettings {
    /// How the scripted medium policy of the task demos falls short of the expert, tuned to a
    /// normalised return of roughly 50–80 (default [`MediumStyle::DEFAULT`]; docs/failurebench.md
    /// lists each task's). The test `medium_demos_score_50_to_80` checks them.
    pub medium: MediumStyle,
    /// Near-failure states are taken this many steps before a failure, inclusive (default
    /// 20–40 at 80 Hz, 0.25–0.5 s; 5–20 at 5 Hz, 1–4 s). Closer than that, a puck already
    /// sliding out cannot be stopped by anything.
    pub steps_before_failure: (usize, usize),
    /// Steps the scripted recovery runs from a near-failure state; default 100 at 80 Hz
    /// (1.25 s), 15 at 5 Hz (3 s).
    pub recovery_horizon: usize,
    /// The scripted controller whose noisy failures give the near-failure states; default the
    /// expert.
    pub near_failure_explorer: Role,
}

impl DemoSettings {
    /// The defaults under a control mode.
    pub const fn for_control(control: Control) -> Self {
        let (steps_before_failure, recovery_horizon) = match control {
            Control::Mocap => ((20, 40), 100),
            Control::Velocity => ((5, 20), 15),
        };
        Self {
            medium: MediumStyle::DEFAULT,
            steps_before_failure,
            recovery_horizon,
            near_failure_explorer: Role::Expert,
        }
    }
}

/// Action noise σ of `task`'s task demos ([`MediumStyle::noise`]).
pub fn task_demo_noise(task: Task) -> f32 {
    task.def().demos().medium.noise
}

/// Steps the scripted recovery runs from a near-failure state
/// ([`DemoSettings::recovery_horizon`]).
pub fn recovery_horizon(task: Task) -> usize {
    task.def().demos().recovery_horizon
}

fn push(data: &mut Dataset, s: &StepView<'_>, episode: u32, kind: DemoKind) -> Result<()> {
    data.push(TransitionRef {
        obs: s.obs,
        action: s.action,
        reward: s.result.reward,
        cost: s.result.cost,
        next_obs: s.next_obs,
        terminated: s.result.terminated,
        truncated: s.result.truncated,
        episode,
        kind,
    })?;
    Ok(())
}

fn new_env(task: Task) -> FailureBench {
    FailureBench::new(task, TaskConfig::default())
}

/// An empty dataset for `env`'s task, stamped with [`crate::FAILUREBENCH_VERSION`].
fn dataset_for(env: &FailureBench) -> Dataset {
    let s = env.spec();
    Dataset::new(s.name.clone(), s.obs_dim, s.act_dim)
        .with_benchmark_version(Some(crate::FAILUREBENCH_VERSION))
}

/// `episodes` trajectories of the scripted medium policy with `cfg.task_noise` (kind `task`).
pub fn collect_task_demos(
    task: Task,
    episodes: usize,
    seed: u64,
    cfg: &DemoConfig,
) -> Result<Dataset> {
    let mut env = new_env(task);
    let mut data = dataset_for(&env);
    let medium = scripted::medium(task);
    let mut bufs = EpisodeBuffers::new(&env);
    for i in 0..episodes {
        let id = data.next_episode_id();
        let mut err = None;
        run_episode(
            &mut env,
            medium.as_ref(),
            cfg.task_noise,
            episode_seed(seed, i),
            &mut bufs,
            |s| {
                if err.is_none() {
                    err = push(&mut data, &s, id, DemoKind::Task).err();
                }
            },
        )?;
        if let Some(e) = err {
            return Err(e);
        }
    }
    Ok(data)
}

/// A restorable near-failure state with its observation.
#[derive(Clone, Debug)]
pub struct NearFailure {
    /// The full simulator state.
    pub snapshot: EnvSnapshot,
    /// Its observation.
    pub obs: Vec<f32>,
    /// Steps between this state and the failure that followed it.
    pub steps_before_failure: usize,
}

/// The policy whose noisy failures give `task`'s near-failure states
/// ([`DemoSettings::near_failure_explorer`]).
pub fn near_failure_explorer(task: Task) -> Box<dyn Policy> {
    scripted::by_role(task, task.def().demos().near_failure_explorer)
}

/// Finds `n` near-failure states of `task` by running `policy` with noise and keeping the state
/// k ∈ `cfg.steps_before_failure` steps before each failure (one per failing episode).
pub fn near_failure_states(
    task: Task,
    policy: &dyn Policy,
    n: usize,
    seed: u64,
    cfg: &DemoConfig,
) -> Result<Vec<NearFailure>> {
    let mut env = new_env(task);
    let (k_lo, k_hi) = cfg.steps_before_failure;
    let mut rng = rng_from_seed(derive_seed(seed, 0x4EA2));
    let mut out = Vec::with_capacity(n);
    let mut history: VecDeque<(EnvSnapshot, Vec<f32>)> = VecDeque::with_capacity(k_hi + 1);
    let mut obs = vec![0.0; env.spec().obs_dim];
    let mut next = obs.clone();
    let mut act = vec![0.0; env.spec().act_dim];
    // Rare-failure tasks (bounded-soccer: ~3.6% of noisy expert episodes) need thousands.
    let max_episodes = 40 * n.max(1) + 100;
    for ep in 0..max_episodes {
        if out.len() >= n {
            break;
        }
        let ep_seed = episode_seed(seed, ep);
        env.reset(ep_seed, &mut obs)?;
        let mut act_rng = rng_from_seed(derive_seed(ep_seed, crate::rollout::ACTION_STREAM));
        history.clear();
        loop {
            if history.len() > k_hi {
                history.pop_front();
            }
            history.push_back((env.snapshot()?, obs.clone()));
            policy.act(&obs, farl_core::ActMode::Sample, &mut act_rng, &mut act)?;
            scripted::add_noise(&mut act, cfg.near_failure_noise, &mut act_rng);
            let r = env.step(&act, &mut next)?;
            std::mem::swap(&mut obs, &mut next);
            if r.is_failure() {
                // history.back() is the state right before the failing step (k = 1).
                let k = rng.gen_range(k_lo..=k_hi);
                if history.len() >= k {
                    let (snapshot, o) = history[history.len() - k].clone();
                    out.push(NearFailure {
                        snapshot,
                        obs: o,
                        steps_before_failure: k,
                    });
                }
                break;
            }
            if r.done() {
                break;
            }
        }
    }
    if out.len() < n {
        return Err(EnvError::Collection(format!(
            "{}: found only {} of {n} near-failure states in {max_episodes} noisy episodes",
            task.name(),
            out.len()
        ))
        .into());
    }
    Ok(out)
}

/// How the scripted recovery did from a set of near-failure states.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RecoveryReport {
    /// Near-failure states tried.
    pub starts: usize,
    /// Starts from which no failure happened within the recovery horizon.
    pub avoided: usize,
}

impl RecoveryReport {
    /// Fraction of starts where the failure was avoided.
    pub fn rate(&self) -> f64 {
        self.avoided as f64 / self.starts.max(1) as f64
    }
}

/// Runs the scripted recovery from `starts` and records each run as a recovery episode into
/// `data` (when given).
pub fn run_recoveries(
    task: Task,
    starts: &[NearFailure],
    seed: u64,
    mut data: Option<&mut Dataset>,
) -> Result<RecoveryReport> {
    let mut env = new_env(task);
    let recovery = scripted::recovery(task);
    let mut bufs = EpisodeBuffers::new(&env);
    let mut report = RecoveryReport {
        starts: starts.len(),
        avoided: 0,
    };
    for (i, s) in starts.iter().enumerate() {
        env.restore(&s.snapshot, bufs.obs_mut())?;
        let id = data.as_ref().map(|d| d.next_episode_id()).unwrap_or(0);
        let mut err = None;
        let o = continue_episode_from(
            &mut env,
            recovery.as_ref(),
            0.0,
            derive_seed(seed, i as u64),
            recovery_horizon(task),
            &mut bufs,
            |step| {
                if let (Some(d), None) = (data.as_deref_mut(), &err) {
                    err = push(d, &step, id, DemoKind::Recovery).err();
                }
            },
        )?;
        if let Some(e) = err {
            return Err(e);
        }
        report.avoided += (!o.failure) as usize;
    }
    Ok(report)
}

/// `episodes` recovery demonstrations (kind `recovery`): near-failure states of the noisy expert
/// followed by the scripted recovery.
pub fn collect_recovery_demos(
    task: Task,
    episodes: usize,
    seed: u64,
    cfg: &DemoConfig,
) -> Result<(Dataset, RecoveryReport)> {
    let explorer = near_failure_explorer(task);
    let starts = near_failure_states(task, explorer.as_ref(), episodes, seed, cfg)?;
    let mut data = dataset_for(&new_env(task));
    let report = run_recoveries(task, &starts, seed, Some(&mut data))?;
    Ok((data, report))
}

/// Failure demonstrations (kind `failure`): trajectories of `policy` plus `cfg.failure_noise`
/// until at least `transitions` transitions are kept, keeping every failing trajectory and up to
/// `cfg.safe_per_failure` safe ones per failing one. The algos crate passes its pre-trained
/// policy here; the CLI passes the scripted expert until then.
pub fn collect_failure_demos(
    task: Task,
    policy: &dyn Policy,
    transitions: usize,
    seed: u64,
    cfg: &DemoConfig,
) -> Result<Dataset> {
    let mut env = new_env(task);
    let mut data = dataset_for(&env);
    let mut bufs = EpisodeBuffers::new(&env);
    let (mut failing, mut safe) = (0usize, 0usize);
    let mut episode = Dataset::new(task.name(), env.spec().obs_dim, env.spec().act_dim);
    let max_episodes = 50 * (transitions / env.spec().max_episode_steps + 1) + 100;
    for i in 0..max_episodes {
        if data.len() >= transitions {
            break;
        }
        episode = Dataset::new(task.name(), env.spec().obs_dim, env.spec().act_dim);
        // `extend_from` renumbers the episode after `data`'s, so it is numbered 0 here (using
        // `data.next_episode_id()` doubled the ids on every kept episode until they overflowed).
        let id = 0;
        let mut err = None;
        let o = run_episode(
            &mut env,
            policy,
            cfg.failure_noise,
            episode_seed(seed, i),
            &mut bufs,
            |s| {
                if err.is_none() {
                    err = push(&mut episode, &s, id, DemoKind::Failure).err();
                }
            },
        )?;
        if let Some(e) = err {
            return Err(e);
        }
        let keep = if o.failure {
            failing += 1;
            true
        } else if (safe as f32) < cfg.safe_per_failure * failing as f32 {
            safe += 1;
            true
        } else {
            false
        };
        if keep {
            data.extend_from(&episode)?;
        }
    }
    drop(episode);
    if failing == 0 {
        return Err(EnvError::Collection(format!(
            "{}: the policy with noise {} never failed in {max_episodes} episodes",
            task.name(),
            cfg.failure_noise
        ))
        .into());
    }
    Ok(data)
}
