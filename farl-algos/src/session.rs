//! Resumable online runs. A session on an arm gets interrupted (Ctrl-C, a crash, a kill, a
//! power cut of the workstation), and what it has learnt must not be lost: the runner saves the
//! session into a folder after every episode (one env) or after an update at most every
//! [`SAVE_EVERY_SECS`] (several envs), and a run started with `resume` continues from the last
//! save with the same policy, optimiser, partial rollout, random streams and counters.
//!
//! Layout of the folder: `state.json` (the runner's counters and report, its random stream, the
//! episode each env had just started, and which learner state is current) and
//! `learner-<generation>/` (what [`Learner::save_state`] wrote). A save writes the new learner
//! folder first, then replaces `state.json` atomically, then removes the previous folder, so a
//! kill at any point leaves the last complete save in place.
//!
//! With one env (a robot), a run resumed after episode k starts episode k + 1, and on a
//! deterministic env it continues exactly as the uninterrupted run would have. An episode cut
//! by the interruption is not kept: its steps come after the last save.

use std::path::{Path, PathBuf};
use std::time::Instant;

use farl_core::io::write_atomic;
use farl_core::rng::{FarlRng, RngState};
use farl_core::{Error, Learner, Metrics, Result, VecEnv};
use serde::{Deserialize, Serialize};

use crate::runner::RunReport;

/// With several envs, the least seconds between two saves (a save follows an update).
pub const SAVE_EVERY_SECS: f64 = 30.0;

/// The session folder a run keeps under its output folder.
pub const SESSION_DIR: &str = "session";

const STATE: &str = "state.json";
const FORMAT: u32 = 1;

/// Where a run keeps its session, and what a resumed run must match.
#[derive(Clone, Debug)]
pub struct SessionOptions {
    /// The session's folder (created).
    pub dir: PathBuf,
    /// Continue the session saved there; `false` starts one, refused where one is saved.
    pub resume: bool,
    /// What the session was made with (the experiment's config, its pre-training, the env
    /// count): a resume with another is refused, naming the difference.
    pub identity: String,
}

/// The runner's side of a saved session.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SavedRun {
    /// The report up to the save (its `interventions`: the shield's total so far).
    pub report: RunReport,
    /// The action-sampling stream.
    pub rng: RngState,
    /// The episode each env had just started, as [`VecEnv::resume_episode_counts`] takes it.
    pub episode_counts: Vec<u64>,
    /// The losses of the last update, recorded with the next finished episodes.
    pub last_losses: Metrics,
    /// Env steps at which the next periodic evaluation is due.
    pub next_eval: usize,
}

#[derive(Serialize, Deserialize)]
struct StateJson {
    format: u32,
    identity: String,
    generation: u64,
    run: SavedRun,
}

/// Where a saved session stands: finished episodes and env steps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SessionPoint {
    /// Episodes finished before the save.
    pub episodes: usize,
    /// Env steps taken before it.
    pub env_steps: usize,
}

/// Where the session saved in `dir` stands, or `None` without one.
pub fn saved_point(dir: &Path) -> Result<Option<SessionPoint>> {
    Ok(read_state(dir)?.map(|s| SessionPoint {
        episodes: s.run.report.episodes.len(),
        env_steps: s.run.report.env_steps,
    }))
}

fn read_state(dir: &Path) -> Result<Option<StateJson>> {
    let path = dir.join(STATE);
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(&path, e)),
    };
    let state: StateJson = serde_json::from_slice(&bytes).map_err(|e| Error::Config {
        context: path.display().to_string(),
        message: format!("not a saved session: {e}"),
    })?;
    if state.format != FORMAT {
        return Err(Error::Config {
            context: path.display().to_string(),
            message: format!("session format {}, this build reads {FORMAT}", state.format),
        });
    }
    Ok(Some(state))
}

/// An open session: saves the run, and hands a resumed run its saved state once.
pub struct Session {
    opts: SessionOptions,
    generation: u64,
    last_save: Option<Instant>,
}

impl Session {
    /// Opens the session `opts` names: a fresh one (refused where one is saved) or the saved
    /// one (refused where none is, or one made with another identity), with its saved run.
    pub fn open(opts: &SessionOptions) -> Result<(Self, Option<SavedRun>)> {
        let context = || opts.dir.display().to_string();
        let saved = read_state(&opts.dir)?;
        let (generation, run) = match (saved, opts.resume) {
            (None, false) => (0, None),
            (Some(s), false) => {
                return Err(Error::Config {
                    context: context(),
                    message: format!(
                        "holds a saved session ({} episodes, {} env steps); resume it (--resume) or write the run elsewhere",
                        s.run.report.episodes.len(),
                        s.run.report.env_steps
                    ),
                })
            }
            (None, true) => {
                return Err(Error::Config {
                    context: context(),
                    message: "holds no saved session to resume".into(),
                })
            }
            (Some(s), true) if s.identity != opts.identity => {
                return Err(Error::Config {
                    context: context(),
                    message: format!(
                        "the saved session was made with another experiment: {}",
                        first_difference(&s.identity, &opts.identity)
                    ),
                })
            }
            (Some(s), true) => (s.generation, Some(s.run)),
        };
        std::fs::create_dir_all(&opts.dir).map_err(|e| Error::io(&opts.dir, e))?;
        let session = Self {
            opts: opts.clone(),
            generation,
            last_save: None,
        };
        Ok((session, run))
    }

    /// The learner state of the current save.
    pub fn learner_dir(&self) -> PathBuf {
        self.learner_dir_of(self.generation)
    }

    fn learner_dir_of(&self, generation: u64) -> PathBuf {
        self.opts.dir.join(format!("learner-{generation}"))
    }

    /// True when a save is due after a step: an episode ended with one env, or an update ran
    /// with several and the last save is at least [`SAVE_EVERY_SECS`] old.
    pub fn due(&self, venv: &VecEnv, updated: bool) -> bool {
        match venv.len() {
            1 => !venv.finished().is_empty(),
            _ => {
                updated
                    && self
                        .last_save
                        .is_none_or(|t| t.elapsed().as_secs_f64() >= SAVE_EVERY_SECS)
            }
        }
    }

    /// Saves `learner` and `run` as the session's next generation.
    pub fn save(&mut self, learner: &dyn Learner, run: SavedRun) -> Result<()> {
        let next = self.generation + 1;
        let dir = self.learner_dir_of(next);
        // Left by a save that was killed before its `state.json`: never the current one.
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        }
        learner.save_state(&dir)?;
        let state = StateJson {
            format: FORMAT,
            identity: self.opts.identity.clone(),
            generation: next,
            run,
        };
        let text = serde_json::to_vec(&state).map_err(|e| Error::Config {
            context: self.opts.dir.display().to_string(),
            message: format!("the session does not serialise: {e}"),
        })?;
        write_atomic(self.opts.dir.join(STATE), &text)?;
        let previous = self.learner_dir();
        self.generation = next;
        self.last_save = Some(Instant::now());
        if previous.exists() {
            std::fs::remove_dir_all(&previous).map_err(|e| Error::io(&previous, e))?;
        }
        Ok(())
    }
}

impl SavedRun {
    /// The run's state now: `report` (with the shield's total `interventions`), the sampling
    /// stream, the episode each env is in, the last losses and the next evaluation.
    pub fn now(
        report: &RunReport,
        rng: &FarlRng,
        venv: &VecEnv,
        last_losses: &Metrics,
        next_eval: usize,
    ) -> Self {
        Self {
            report: report.clone(),
            rng: RngState::of(rng),
            episode_counts: venv
                .episode_counts()
                .iter()
                .map(|c| c.saturating_sub(1))
                .collect(),
            last_losses: last_losses.clone(),
            next_eval,
        }
    }
}

/// The first line where two identities differ, both sides shown.
fn first_difference(saved: &str, now: &str) -> String {
    let mut a = saved.lines();
    let mut b = now.lines();
    loop {
        match (a.next(), b.next()) {
            (Some(x), Some(y)) if x == y => continue,
            (x, y) => {
                return format!(
                    "saved `{}`, now `{}`",
                    x.unwrap_or("(nothing)"),
                    y.unwrap_or("(nothing)")
                )
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ppo::{PpoConfig, PpoLearner};
    use crate::runner::{run_online, RunOptions};
    use crate::toy::reach_vec;
    use farl_core::registry::build_learner;
    use farl_core::{BuildContext, Env};
    use farl_models::checkpoint::Checkpoint;

    fn ppo() -> Box<dyn Learner> {
        // A rollout shorter than an episode, so saves fall mid-rollout with steps pending.
        let cfg = PpoConfig {
            rollout_steps: 48,
            minibatch: 16,
            epochs: 2,
            hidden: vec![8],
            ..PpoConfig::default()
        };
        Box::new(PpoLearner::from_scratch(cfg, 2, 1, 5).unwrap())
    }

    fn ppo_lag() -> Box<dyn Learner> {
        let ctx = BuildContext {
            seed: 5,
            env_spec: Some(crate::toy::Reach::new().spec().clone()),
            artifacts: None,
        };
        let cfg: toml::Table = toml::from_str(
            "lambda_lr = 0.5\n[ppo]\nrollout_steps = 48\nminibatch = 16\nepochs = 2\nhidden = [8]",
        )
        .unwrap();
        build_learner("ppo-lag", &cfg, &ctx).unwrap()
    }

    fn options(dir: &Path, episodes: usize, resume: bool) -> RunOptions {
        RunOptions {
            steps: 1_000_000,
            episodes: Some(episodes),
            seed: 9,
            expert_return: None,
            stop: None,
            session: Some(SessionOptions {
                dir: dir.to_path_buf(),
                resume,
                identity: "toy\nppo\n".into(),
            }),
        }
    }

    /// The actor's weights as saved.
    fn actor_weights(learner: &dyn Learner, dir: &Path) -> Vec<f32> {
        learner.save(dir).unwrap();
        let actor =
            farl_models::GaussianPolicy::load(dir.join(crate::artifacts::TASK_ACTOR)).unwrap();
        actor.store().flat()
    }

    /// Runs 9 episodes at once, and as 4 then (a new learner and env, as after a kill) 5 more.
    fn uninterrupted_and_resumed(make: fn() -> Box<dyn Learner>) -> [(RunReport, Vec<f32>); 2] {
        let root = tempfile::tempdir().unwrap();
        let (a, b) = (root.path().join("a"), root.path().join("b"));
        let go = |learner: &mut dyn Learner, opts: &RunOptions| {
            run_online(&mut reach_vec(1, 2), learner, None, opts, |_, _| {}).unwrap()
        };
        let mut whole = make();
        let full = go(whole.as_mut(), &options(&a, 9, false));
        let part = go(make().as_mut(), &options(&b, 4, false));
        assert_eq!(part.episodes.len(), 4);
        assert_eq!(saved_point(&b).unwrap().unwrap().episodes, 4);
        let mut second = make();
        let resumed = go(second.as_mut(), &options(&b, 9, true));
        [
            (full, actor_weights(whole.as_ref(), &root.path().join("wa"))),
            (
                resumed,
                actor_weights(second.as_ref(), &root.path().join("wb")),
            ),
        ]
    }

    #[test]
    fn a_resumed_session_continues_exactly_as_the_uninterrupted_run() {
        for make in [ppo as fn() -> Box<dyn Learner>, ppo_lag] {
            let [(full, full_actor), (resumed, resumed_actor)] = uninterrupted_and_resumed(make);
            assert!(full.updates.len() >= 3, "updates: {}", full.updates.len());
            assert_eq!(resumed.episodes, full.episodes);
            assert_eq!(resumed.updates, full.updates);
            assert_eq!(resumed.env_steps, full.env_steps);
            assert_eq!(resumed_actor, full_actor, "the same policy at the end");
        }
    }

    #[test]
    fn a_session_is_not_overwritten_resumed_from_nothing_or_with_another_experiment() {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("s");
        let mut l = ppo();
        let go = |l: &mut dyn Learner, opts: &RunOptions| {
            run_online(&mut reach_vec(1, 2), l, None, opts, |_, _| {})
                .err()
                .map(|e| e.to_string())
        };
        let nothing = go(l.as_mut(), &options(&dir, 2, true)).unwrap();
        assert!(nothing.contains("no saved session"), "{nothing}");
        assert_eq!(go(l.as_mut(), &options(&dir, 2, false)), None);
        let again = go(ppo().as_mut(), &options(&dir, 3, false)).unwrap();
        assert!(
            again.contains("holds a saved session (2 episodes"),
            "{again}"
        );
        let mut other = options(&dir, 3, true);
        other.session.as_mut().unwrap().identity = "toy\nppo-lag\n".into();
        let err = go(ppo().as_mut(), &other).unwrap();
        assert!(err.contains("saved `ppo`, now `ppo-lag`"), "{err}");
        // Another learner's state is refused by the learner, naming the file.
        let err = go(ppo_lag().as_mut(), &options(&dir, 3, true)).unwrap();
        assert!(err.contains("learner.state"), "{err}");
        // One learner state folder at a time: the previous save's is removed.
        let learners = std::fs::read_dir(&dir)
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .starts_with("learner-")
            })
            .count();
        assert_eq!(learners, 1);
    }
}
