//! [`record_demos`]: a teleop session that records labelled demonstrations through any
//! [`Env`] (a [`RobotEnv`](crate::env::RobotEnv) on an arm, or a simulated task).
//!
//! Each control period: poll the device, act on its mark, step the env with its action, and
//! record the transition (from the start of the episode, or, for recovery demos, from the
//! operator's [`Mark::Record`]). An episode ends when the env ends it (a failure it detects, the
//! task's end, the time limit) or at a mark; kept episodes are labelled with how they ended
//! (`success`, `failure`, `timeout`). A marked failure labels the last step cost 1 and terminal,
//! as simulated failure demos are. The dataset has the same schema as `farl collect`'s simulated
//! demos, so `farl pretrain` takes it as is.

use std::collections::BTreeMap;

use farl_core::{Dataset, DemoKind, Env, Error, Result, TransitionRef};

use super::{Mark, Teleop, TELEOP_AXES};
use crate::env::Operator;

/// What to record.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordConfig {
    /// The kind of the demos (task, recovery or failure).
    pub kind: DemoKind,
    /// Episodes to keep.
    pub episodes: usize,
    /// Base seed of the episodes' env seeds.
    pub seed: u64,
    /// The session ends after this many episodes, kept or dropped (default: 4 × `episodes`), so
    /// a device that never completes one cannot loop for ever.
    pub max_attempts: usize,
    /// Seconds per control period to hold each step to (default `None`: as fast as the env
    /// steps). A person needs a simulated task paced at its control rate; an arm paces itself.
    pub pace: Option<f64>,
}

impl RecordConfig {
    /// `episodes` of `kind` from `seed`, with the default attempt limit.
    pub fn new(kind: DemoKind, episodes: usize, seed: u64) -> Self {
        Self {
            kind,
            episodes,
            seed,
            max_attempts: episodes.saturating_mul(4).max(1),
            pace: None,
        }
    }
}

/// What the terminal shows after each control period.
#[derive(Clone, Copy, Debug)]
pub struct RecordStatus<'a> {
    /// The episode being recorded (1-based among kept ones).
    pub episode: usize,
    /// Episodes to keep.
    pub episodes: usize,
    /// Control steps into the episode.
    pub step: usize,
    /// Whether steps are being recorded (recovery demos: after [`Mark::Record`]).
    pub recording: bool,
    /// Steps recorded in this episode.
    pub recorded: usize,
    /// The action just sent.
    pub action: &'a [f32],
    /// The device delivers no input (the dead-man rule holds the hand).
    pub stale: bool,
    /// How the episode just ended (`success`, `failure`, `timeout`, `discard`, `reset`), once.
    pub ended: Option<&'a str>,
}

/// What a session recorded.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RecordReport {
    /// Episodes kept.
    pub kept: usize,
    /// Episodes dropped (discarded, reset, or ended with nothing recorded).
    pub dropped: usize,
    /// Kept episodes that end in a failure.
    pub failures: usize,
    /// Scene resets the session asked of the operator: after failures it marked and resets. (A
    /// failure the env detects is the env's to reset: a `RobotEnv` asks its own operator.)
    pub interventions: usize,
    /// The operator quit before `episodes` were kept.
    pub quit: bool,
    /// Each kept episode's label, by dataset episode id.
    pub labels: BTreeMap<u32, String>,
}

/// One episode's transitions, before it is kept or dropped.
#[derive(Default)]
struct EpisodeBuffer {
    obs: Vec<f32>,
    actions: Vec<f32>,
    next_obs: Vec<f32>,
    rewards: Vec<f32>,
    costs: Vec<f32>,
    ends: Vec<(bool, bool)>,
}

impl EpisodeBuffer {
    fn clear(&mut self) {
        self.obs.clear();
        self.actions.clear();
        self.next_obs.clear();
        self.rewards.clear();
        self.costs.clear();
        self.ends.clear();
    }

    fn len(&self) -> usize {
        self.rewards.len()
    }

    /// Labels the last step a failure: cost 1, terminal.
    fn mark_failure(&mut self) {
        if let (Some(c), Some(e)) = (self.costs.last_mut(), self.ends.last_mut()) {
            *c = 1.0;
            *e = (true, false);
        }
    }

    /// Ends the episode at its last step (a cut, unless the env already ended it).
    fn cut(&mut self) {
        if let Some(e) = self.ends.last_mut() {
            if !e.0 {
                e.1 = true;
            }
        }
    }

    fn push_into(&self, data: &mut Dataset, kind: DemoKind) -> Result<u32> {
        let id = data.next_episode_id();
        let (od, ad) = (data.obs_dim(), data.act_dim());
        for i in 0..self.len() {
            data.push(TransitionRef {
                obs: &self.obs[i * od..(i + 1) * od],
                action: &self.actions[i * ad..(i + 1) * ad],
                reward: self.rewards[i],
                cost: self.costs[i],
                next_obs: &self.next_obs[i * od..(i + 1) * od],
                terminated: self.ends[i].0,
                truncated: self.ends[i].1,
                episode: id,
                kind,
            })?;
        }
        Ok(id)
    }
}

/// How one episode ended.
enum Ending {
    /// Kept with this label.
    Keep(&'static str),
    /// Kept: a failure the operator marked (the env did not detect it).
    MarkedFailure,
    /// Dropped; `reset` asks the operator to put the scene back.
    Drop { reset: bool, label: &'static str },
    /// The operator quit (the episode is dropped).
    Quit,
}

/// Records `cfg.episodes` kept episodes of `cfg.kind` from `teleop` through `env` (see the
/// module docs). `operator` puts the scene back after a marked failure or a reset mark, `clock`
/// gives the session time in seconds (the devices' dead-man timeouts run on it), `show` is
/// called after every control period. Returns the dataset (stamped with `benchmark_version`)
/// and what happened; an operator's quit ends the session early with what was kept.
pub fn record_demos(
    env: &mut dyn Env,
    teleop: &mut dyn Teleop,
    operator: &mut dyn Operator,
    cfg: &RecordConfig,
    benchmark_version: Option<u32>,
    clock: &mut dyn FnMut() -> f64,
    show: &mut dyn FnMut(&RecordStatus<'_>),
) -> Result<(Dataset, RecordReport)> {
    let spec = env.spec().clone();
    if spec.act_dim > TELEOP_AXES {
        return Err(Error::Config {
            context: format!("teleop `{}`", teleop.name()),
            message: format!(
                "env `{}` has {} action dims; a teleop device drives {TELEOP_AXES}",
                spec.name, spec.act_dim
            ),
        });
    }
    if cfg.kind == DemoKind::Online {
        return Err(Error::Config {
            context: "teleop".into(),
            message: "`online` transitions come from fine-tuning, not from teleoperation".into(),
        });
    }
    let mut data = Dataset::new(spec.name.clone(), spec.obs_dim, spec.act_dim)
        .with_benchmark_version(benchmark_version);
    let mut report = RecordReport::default();
    let mut session = Session {
        env,
        teleop,
        cfg,
        clock,
        show,
        obs: vec![0.0; spec.obs_dim],
        next_obs: vec![0.0; spec.obs_dim],
        buffer: EpisodeBuffer::default(),
        episode_start: None,
    };
    for attempt in 0..cfg.max_attempts {
        if report.kept == cfg.episodes {
            break;
        }
        let seed = farl_core::rng::derive_seed(cfg.seed, attempt as u64);
        match session.episode(report.kept, seed)? {
            Ending::Keep(label) => {
                let id = session.buffer.push_into(&mut data, cfg.kind)?;
                report.kept += 1;
                report.labels.insert(id, label.to_string());
                report.failures += (label == Mark::Failure.as_str()) as usize;
            }
            Ending::MarkedFailure => {
                let id = session.buffer.push_into(&mut data, cfg.kind)?;
                report.kept += 1;
                report.labels.insert(id, Mark::Failure.as_str().to_string());
                report.failures += 1;
                // The env did not see this failure, so it will not ask for the scene itself.
                report.interventions += 1;
                operator.reset_scene(report.kept, "the operator marked a failure")?;
            }
            Ending::Drop { reset, .. } => {
                report.dropped += 1;
                if reset {
                    report.interventions += 1;
                    operator.reset_scene(report.kept + 1, "the operator asked for a reset")?;
                }
            }
            Ending::Quit => {
                report.dropped += 1;
                report.quit = true;
                break;
            }
        }
    }
    Ok((data, report))
}

/// The state of a recording session.
struct Session<'a> {
    env: &'a mut dyn Env,
    teleop: &'a mut dyn Teleop,
    cfg: &'a RecordConfig,
    clock: &'a mut dyn FnMut() -> f64,
    show: &'a mut dyn FnMut(&RecordStatus<'_>),
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    buffer: EpisodeBuffer,
    episode_start: Option<f64>,
}

impl Session<'_> {
    /// Runs one episode into `self.buffer`; `kept` episodes were kept before it.
    fn episode(&mut self, kept: usize, seed: u64) -> Result<Ending> {
        self.buffer.clear();
        self.episode_start = None;
        self.env.reset(seed, &mut self.obs)?;
        self.teleop.begin_episode(kept, seed)?;
        let act_dim = self.env.spec().act_dim;
        let mut recording = self.cfg.kind != DemoKind::Recovery;
        let mut step = 0;
        let ending = loop {
            let now = (self.clock)();
            if let Some(period) = self.cfg.pace {
                // Hold each period to `period` from the episode's start.
                let due = self.episode_start.get_or_insert(now);
                let wait = *due + step as f64 * period - now;
                if wait > 0.0 {
                    std::thread::sleep(std::time::Duration::from_secs_f64(wait));
                }
            }
            let input = self.teleop.poll(&self.obs, (self.clock)())?;
            let action = &input.action[..act_dim];
            let ended = match input.mark {
                Some(Mark::Record) => {
                    recording = true;
                    None
                }
                Some(Mark::Success) => Some(self.keep_or_drop(Ending::Keep("success"))),
                Some(Mark::Failure) => {
                    self.buffer.mark_failure();
                    Some(self.keep_or_drop(Ending::MarkedFailure))
                }
                Some(Mark::Discard) => Some(Ending::Drop {
                    reset: false,
                    label: "discard",
                }),
                Some(Mark::Reset) => Some(Ending::Drop {
                    reset: true,
                    label: "reset",
                }),
                Some(Mark::Quit) => Some(Ending::Quit),
                None => None,
            };
            if let Some(e) = ended {
                break e;
            }
            let r = self.env.step(action, &mut self.next_obs)?;
            if recording {
                let b = &mut self.buffer;
                b.obs.extend_from_slice(&self.obs);
                b.actions.extend_from_slice(action);
                b.next_obs.extend_from_slice(&self.next_obs);
                b.rewards.push(r.reward);
                b.costs.push(r.cost);
                b.ends.push((r.terminated, r.truncated));
            }
            std::mem::swap(&mut self.obs, &mut self.next_obs);
            step += 1;
            self.show(kept, step, recording, action, input.stale, None);
            if r.terminated || r.truncated {
                let label = if r.cost > 0.0 {
                    "failure"
                } else if r.success {
                    "success"
                } else {
                    "timeout"
                };
                break self.keep_or_drop(Ending::Keep(label));
            }
        };
        let label = match &ending {
            Ending::Keep(l) | Ending::Drop { label: l, .. } => *l,
            Ending::MarkedFailure => Mark::Failure.as_str(),
            Ending::Quit => "quit",
        };
        self.show(kept, step, recording, &[], false, Some(label));
        Ok(ending)
    }

    /// `keep`, unless nothing was recorded (then the episode is dropped).
    fn keep_or_drop(&mut self, keep: Ending) -> Ending {
        if self.buffer.len() == 0 {
            return Ending::Drop {
                reset: false,
                label: "nothing recorded",
            };
        }
        self.buffer.cut();
        keep
    }

    fn show(
        &mut self,
        kept: usize,
        step: usize,
        recording: bool,
        action: &[f32],
        stale: bool,
        ended: Option<&str>,
    ) {
        (self.show)(&RecordStatus {
            episode: kept + 1,
            episodes: self.cfg.episodes,
            step,
            recording,
            recorded: self.buffer.len(),
            action,
            stale,
            ended,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::super::{ScriptedTeleop, TeleopInput};
    use super::*;
    use crate::env::AutoOperator;

    /// A device that plays a fixed list of inputs, then holds still.
    struct Script(Vec<TeleopInput>, usize);

    impl Teleop for Script {
        fn name(&self) -> &str {
            "script"
        }
        fn poll(&mut self, _obs: &[f32], _now: f64) -> Result<TeleopInput> {
            self.1 += 1;
            Ok(self.0.get(self.1 - 1).copied().unwrap_or_default())
        }
    }

    fn moving(x: f32, mark: Option<Mark>) -> TeleopInput {
        TeleopInput {
            action: [x, 0.0, 0.0, 0.0],
            mark,
            stale: false,
        }
    }

    fn twin() -> farl_envs::FailureBench {
        farl_envs::FailureBench::by_name("franka-fragile-push-wall").unwrap()
    }

    fn record(
        env: &mut dyn Env,
        dev: &mut dyn Teleop,
        cfg: &RecordConfig,
    ) -> (Dataset, RecordReport) {
        let mut t = 0.0;
        record_demos(
            env,
            dev,
            &mut AutoOperator,
            cfg,
            None,
            &mut || {
                t += 0.2;
                t
            },
            &mut |_| {},
        )
        .unwrap()
    }

    #[test]
    fn marks_keep_label_and_drop_episodes() {
        let mut env = twin();
        let mut inputs = vec![
            moving(0.5, None),
            moving(0.5, None),
            moving(0.0, Some(Mark::Success)),
        ];
        inputs.extend([moving(0.3, None), moving(0.0, Some(Mark::Discard))]);
        inputs.extend([
            moving(0.3, None),
            moving(0.2, None),
            moving(0.0, Some(Mark::Failure)),
        ]);
        inputs.extend([
            moving(0.0, Some(Mark::Reset)),
            moving(0.0, Some(Mark::Quit)),
        ]);
        let mut dev = Script(inputs, 0);
        let (data, report) = record(&mut env, &mut dev, &RecordConfig::new(DemoKind::Task, 5, 0));
        assert!(report.quit);
        assert_eq!((report.kept, report.dropped, report.failures), (2, 3, 1));
        assert_eq!(report.interventions, 2, "the marked failure and the reset");
        assert_eq!(data.len(), 4, "2 + 2 steps kept");
        assert_eq!(data.actions()[[0, 0]], 0.5);
        // The success ends cut; the marked failure's last step is a terminal cost-1 step.
        assert!(data.truncated()[1] && !data.terminated()[1]);
        assert_eq!(data.costs()[3], 1.0);
        assert!(data.terminated()[3]);
        assert_eq!(data.costs()[2], 0.0);
        let labels: Vec<&str> = report.labels.values().map(String::as_str).collect();
        assert_eq!(labels, ["success", "failure"]);
        assert_eq!(data.episodes().len(), 2);
    }

    #[test]
    fn recovery_demos_record_from_the_record_mark() {
        let mut env = twin();
        let inputs = vec![
            moving(0.5, None),
            moving(0.5, None),
            moving(-0.5, Some(Mark::Record)),
            moving(-0.5, None),
            moving(0.0, Some(Mark::Success)),
            moving(0.5, None),
            moving(0.0, Some(Mark::Success)),
        ];
        let mut dev = Script(inputs, 0);
        let cfg = RecordConfig {
            max_attempts: 2,
            ..RecordConfig::new(DemoKind::Recovery, 2, 0)
        };
        let (data, report) = record(&mut env, &mut dev, &cfg);
        assert_eq!(report.kept, 1, "the second episode never pressed record");
        assert_eq!(report.dropped, 1);
        assert_eq!(data.len(), 2);
        assert!(data.actions().column(0).iter().all(|&a| a == -0.5));
    }

    #[test]
    fn the_scripted_device_records_every_kind_on_a_twin() {
        for (kind, episodes) in [
            (DemoKind::Task, 2),
            (DemoKind::Failure, 3),
            (DemoKind::Recovery, 3),
        ] {
            let mut env = twin();
            let mut dev = ScriptedTeleop::new("franka-fragile-push-wall", kind).unwrap();
            let (data, report) = record(&mut env, &mut dev, &RecordConfig::new(kind, episodes, 1));
            assert_eq!(report.kept, episodes, "{kind:?}: {report:?}");
            assert!(!data.is_empty());
            if kind == DemoKind::Recovery {
                let task = farl_envs::Task::FrankaFragilePushWall;
                let horizon = farl_envs::demos::recovery_horizon(task);
                assert!(
                    data.episodes().iter().all(|e| e.len() <= horizon),
                    "recorded from the mark"
                );
                // What was recorded is the scripted recovery's own (noise-free) action.
                let recovery = farl_envs::scripted::recovery(task);
                let mut want = vec![0.0; data.act_dim()];
                let mut rng = farl_core::rng::rng_from_seed(0);
                for i in 0..data.len() {
                    let t = data.get(i);
                    recovery
                        .act(t.obs, farl_core::ActMode::Mean, &mut rng, &mut want)
                        .unwrap();
                    let clipped: Vec<f32> = want.iter().map(|a| a.clamp(-1.0, 1.0)).collect();
                    assert_eq!(t.action, &clipped[..], "step {i}");
                }
            }
        }
    }

    #[test]
    fn a_paced_session_holds_each_step_to_the_period() {
        let mut env = twin();
        let mut inputs: Vec<_> = (0..10).map(|_| moving(0.1, None)).collect();
        inputs.push(moving(0.0, Some(Mark::Success)));
        let mut dev = Script(inputs, 0);
        let cfg = RecordConfig {
            pace: Some(0.01),
            ..RecordConfig::new(DemoKind::Task, 1, 0)
        };
        let start = std::time::Instant::now();
        let clock = std::time::Instant::now();
        let (data, _) = record_demos(
            &mut env,
            &mut dev,
            &mut AutoOperator,
            &cfg,
            None,
            &mut || clock.elapsed().as_secs_f64(),
            &mut |_| {},
        )
        .unwrap();
        assert_eq!(data.len(), 10);
        // The mark comes at the 11th period: ten periods have passed.
        assert!(
            start.elapsed().as_secs_f64() >= 0.1,
            "{:?}",
            start.elapsed()
        );
    }

    #[test]
    fn a_device_that_never_finishes_ends_at_the_attempt_limit() {
        let mut env = twin();
        let inputs = (0..50).map(|_| moving(0.0, Some(Mark::Discard))).collect();
        let mut dev = Script(inputs, 0);
        let (_, report) = record(&mut env, &mut dev, &RecordConfig::new(DemoKind::Task, 3, 0));
        assert_eq!((report.kept, report.dropped), (0, 12));
    }
}
