//! The online fine-tuning loop: a [`VecEnv`], a [`Learner`] and an optional [`Shield`]. Every
//! vectorised step the learner proposes actions (`Learner::act`), the shield (if any) swaps risky ones for
//! recovery actions, the env executes them, and the learner observes the *executed* transitions;
//! when a rollout is full the learner updates. Per-episode metrics are collected into a
//! [`RunReport`] that writes `metrics.mcap`, `episodes.csv` and `summary.json` atomically.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::time::Instant;

use farl_core::io::mcap_json::JsonMcapWriter;
use farl_core::io::{write_atomic, AtomicFile};
use farl_core::rng::{rng_from_seed, FarlRng};
use farl_core::stats::Stats;
use farl_core::{
    ActMode, Env, Error, FailureKind, Learner, Metrics, Policy, Result, StepBatch, VecEnv,
};
use ndarray::{Array2, ArrayView2};
use serde::{Deserialize, Serialize};

use crate::session::{SavedRun, Session, SessionOptions};
use crate::shield::Shield;

/// Budget and reporting options of one online run.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Total env steps (summed over the VecEnv).
    pub steps: usize,
    /// Also stop once this many episodes have finished (`None`, the default: the step budget
    /// alone). A session on an arm is counted in episodes; with several envs the last step
    /// may finish a few more.
    pub episodes: Option<usize>,
    /// Seed of action sampling.
    pub seed: u64,
    /// Return of the scripted expert on this task (normalised return = 100 · ret / expert).
    pub expert_return: Option<f32>,
    /// Polled before every step: `true` ends the run there, its report marked
    /// [`interrupted`](RunReport::interrupted) (Ctrl-C on an arm; default `None`).
    pub stop: Option<fn() -> bool>,
    /// Keep the run resumable in a session folder ([`crate::session`]; default `None`).
    pub session: Option<SessionOptions>,
}

/// One finished episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Index in finishing order.
    pub episode: usize,
    /// Which env of the VecEnv.
    pub env_index: usize,
    /// Total env steps taken when it ended.
    pub env_steps: usize,
    /// Sum of rewards.
    pub ret: f32,
    /// 100 · ret / expert return, when the expert return is known.
    pub normalized_return: Option<f32>,
    /// Steps.
    pub length: usize,
    /// Success at the last step.
    pub success: bool,
    /// At least one constraint violation (the paper's "failure episode").
    pub failure: bool,
    /// Steps with a constraint violation: the episode's failure state-action pairs (the
    /// paper's real-world metric; 1 for a failure episode where failures end the episode).
    #[serde(default)]
    pub failure_steps: u32,
    /// The kind of the episode's first failure (`boundary`, `off_table`, ...); `None` without
    /// one.
    #[serde(default)]
    pub failure_kind: Option<FailureKind>,
    /// Actions the shield replaced in this episode.
    pub interventions: u32,
    /// Losses of the most recent learner update before the episode ended.
    pub losses: Metrics,
}

/// One learner update.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UpdateRecord {
    /// Env steps when it ran.
    pub env_steps: usize,
    /// What the learner reported.
    pub metrics: Metrics,
}

/// Mean-action evaluations of the policy during a run, on an env of their own: outside the
/// run's step budget and its steps/s figure, so they change nothing the run does.
pub struct PeriodicEval {
    /// The env evaluated on (not one of the run's).
    pub env: Box<dyn Env>,
    /// Evaluates after the first update at or past every multiple of this many env steps, and
    /// once before the first step.
    pub every_steps: usize,
    /// Episodes per evaluation.
    pub episodes: usize,
    /// Base seed of the episodes: every evaluation runs the same episodes.
    pub seed: u64,
}

impl PeriodicEval {
    fn measure(
        &mut self,
        policy: &dyn Policy,
        env_steps: usize,
        opts: &RunOptions,
    ) -> Result<EvalPoint> {
        let episodes = farl_envs::rollout::evaluate_episodes(
            self.env.as_mut(),
            policy,
            ActMode::Mean,
            self.episodes,
            self.seed,
        )?;
        let summary = farl_envs::rollout::RolloutStats::of(&episodes);
        let returns: Vec<f64> = episodes.iter().map(|e| e.ret as f64).collect();
        let half_width = Stats::of(&returns).map_or(f64::INFINITY, |s| s.ci95());
        let norm = |v: f64| opts.expert_return.map(|x| 100.0 * v / x as f64);
        Ok(EvalPoint {
            env_steps,
            episodes: summary.episodes,
            mean_return: summary.mean_return,
            normalized_return: norm(summary.mean_return),
            normalized_ci95: norm(half_width).filter(|v| v.is_finite()),
            success_rate: summary.success_rate,
            failure_episodes: summary.failure_episodes,
            failures_by_kind: summary.failures_by_kind,
        })
    }
}

/// One periodic evaluation of the policy's mean action.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalPoint {
    /// Env steps of the run when it was taken.
    pub env_steps: usize,
    /// Episodes evaluated.
    pub episodes: usize,
    /// Their mean return.
    pub mean_return: f64,
    /// Its normalised value, when the expert return is known.
    pub normalized_return: Option<f64>,
    /// Half-width of its 95% interval (`None` also for a single episode).
    pub normalized_ci95: Option<f64>,
    /// Fraction of successful episodes.
    pub success_rate: f64,
    /// Episodes with a failure.
    pub failure_episodes: usize,
    /// Those episodes by the kind of their first failure.
    #[serde(default)]
    pub failures_by_kind: BTreeMap<FailureKind, usize>,
}

/// Everything an online run produced.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct RunReport {
    /// Finished episodes in order.
    pub episodes: Vec<EpisodeRecord>,
    /// Learner updates in order.
    pub updates: Vec<UpdateRecord>,
    /// Env steps taken.
    pub env_steps: usize,
    /// Wall-clock seconds of the loop (env, shield, learner).
    pub wall_secs: f64,
    /// Total shield interventions.
    pub interventions: u64,
    /// Periodic mean-action evaluations, in order (none unless asked for).
    #[serde(default)]
    pub evaluations: Vec<EvalPoint>,
    /// The run was stopped by [`RunOptions::stop`] before its budget was spent.
    #[serde(default)]
    pub interrupted: bool,
}

/// Aggregates for reports and the benchmark table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// Env steps.
    pub env_steps: usize,
    /// Finished episodes.
    pub episodes: usize,
    /// Episodes with at least one failure.
    pub failure_episodes: usize,
    /// Failure state-action pairs: steps with a constraint violation, over all episodes.
    #[serde(default)]
    pub failure_steps: u64,
    /// Those episodes by the kind of their first failure (absent kinds had none).
    #[serde(default)]
    pub failures_by_kind: BTreeMap<FailureKind, usize>,
    /// Mean return of the last `final_window` episodes.
    pub final_return: f32,
    /// Its normalised value, when the expert return is known.
    pub final_normalized_return: Option<f32>,
    /// Mean return of the first `final_window` episodes.
    pub initial_return: f32,
    /// Number of episodes averaged for initial/final.
    pub final_window: usize,
    /// Total shield interventions.
    pub interventions: u64,
    /// Env steps per wall-clock second, shield and updates included.
    pub steps_per_sec: f64,
}

impl RunReport {
    /// Env steps per second over the whole loop.
    pub fn steps_per_sec(&self) -> f64 {
        self.env_steps as f64 / self.wall_secs.max(1e-9)
    }

    /// Episodes with at least one failure.
    pub fn failure_episodes(&self) -> usize {
        self.episodes.iter().filter(|e| e.failure).count()
    }

    /// Failure episodes by the kind of their first failure; the counts add up to
    /// [`failure_episodes`](RunReport::failure_episodes) (a failure episode recorded without a
    /// kind counts as [`FailureKind::CONSTRAINT`]).
    pub fn failures_by_kind(&self) -> BTreeMap<FailureKind, usize> {
        let mut out = BTreeMap::new();
        for e in self.episodes.iter().filter(|e| e.failure) {
            *out.entry(e.failure_kind.unwrap_or(FailureKind::CONSTRAINT))
                .or_insert(0) += 1;
        }
        out
    }

    /// Initial/final returns over windows of `window` episodes, and the totals.
    pub fn summary(&self, window: usize) -> RunSummary {
        // No finished episode averages over none (`final_window` 0), not over one.
        let w = window.max(1).min(self.episodes.len());
        let mean = |eps: &[EpisodeRecord]| {
            eps.iter().map(|e| e.ret).sum::<f32>() / eps.len().max(1) as f32
        };
        let n = self.episodes.len();
        let last = &self.episodes[n.saturating_sub(w)..];
        let norm: Vec<f32> = last.iter().filter_map(|e| e.normalized_return).collect();
        RunSummary {
            env_steps: self.env_steps,
            episodes: n,
            failure_episodes: self.failure_episodes(),
            failure_steps: self.episodes.iter().map(|e| e.failure_steps as u64).sum(),
            failures_by_kind: self.failures_by_kind(),
            final_return: mean(last),
            final_normalized_return: (!norm.is_empty() && norm.len() == last.len())
                .then(|| norm.iter().sum::<f32>() / norm.len() as f32),
            initial_return: mean(&self.episodes[..w.min(n)]),
            final_window: w,
            interventions: self.interventions,
            steps_per_sec: self.steps_per_sec(),
        }
    }

    /// Writes `metrics.mcap` (channels `/farl/episodes`, `/farl/updates`), `episodes.csv` and
    /// `summary.json` into `dir`, each atomically. `episodes.csv` has one row per episode:
    /// `episode,env_index,env_steps,return,normalized_return,length,success,failure,failure_kind,
    /// interventions,loss_actor,loss_critic,failure_steps` (`failure_kind` empty without a
    /// failure).
    pub fn write(&self, dir: &Path, summary_window: usize, meta: &[(&str, String)]) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let mut w = JsonMcapWriter::create(dir.join("metrics.mcap"), "farl.metrics")?;
        let any = serde_json::json!({"type": "object"});
        let ep = w.add_channel("/farl/episodes", "farl.EpisodeRecord", &any)?;
        let up = w.add_channel("/farl/updates", "farl.UpdateRecord", &any)?;
        let ev = w.add_channel("/farl/evaluations", "farl.EvalPoint", &any)?;
        w.write_metadata(
            "farl.run",
            meta.iter()
                .map(|(k, v)| (k.to_string(), v.clone()))
                .collect(),
        )?;
        for e in &self.episodes {
            w.write(ep, e.env_steps as u64, e)?;
        }
        for u in &self.updates {
            w.write(up, u.env_steps as u64, u)?;
        }
        for e in &self.evaluations {
            w.write(ev, e.env_steps as u64, e)?;
        }
        w.finish()?;

        let csv_path = dir.join("episodes.csv");
        let mut f = AtomicFile::create(&csv_path)?;
        let io = |e| Error::io(&csv_path, e);
        writeln!(
            f.writer(),
            "episode,env_index,env_steps,return,normalized_return,length,success,failure,failure_kind,interventions,loss_actor,loss_critic,failure_steps"
        )
        .map_err(io)?;
        for e in &self.episodes {
            let opt = |v: Option<f64>| v.map(|x| format!("{x:.6}")).unwrap_or_default();
            writeln!(
                f.writer(),
                "{},{},{},{:.4},{},{},{},{},{},{},{},{},{}",
                e.episode,
                e.env_index,
                e.env_steps,
                e.ret,
                opt(e.normalized_return.map(f64::from)),
                e.length,
                e.success as u8,
                e.failure as u8,
                e.failure_kind.map(|k| k.to_string()).unwrap_or_default(),
                e.interventions,
                opt(e.losses.get("loss/actor")),
                opt(e.losses.get("loss/critic")),
                e.failure_steps,
            )
            .map_err(io)?;
        }
        f.commit()?;
        let mut s = serde_json::to_value(self.summary(summary_window)).expect("serialisable");
        for (k, v) in meta {
            s[*k] = serde_json::Value::String(v.clone());
        }
        write_atomic(
            dir.join("summary.json"),
            serde_json::to_string_pretty(&s).expect("json").as_bytes(),
        )
    }
}

impl RunReport {
    /// Records the episodes that ended on the last step, with their interventions (whose
    /// counters restart) and the losses of the last update.
    fn record_finished(
        &mut self,
        venv: &VecEnv,
        opts: &RunOptions,
        interventions: &mut [u32],
        losses: &Metrics,
    ) {
        for e in venv.finished() {
            self.episodes.push(EpisodeRecord {
                episode: self.episodes.len(),
                env_index: e.env_index,
                env_steps: self.env_steps,
                ret: e.ret,
                normalized_return: opts.expert_return.map(|x| 100.0 * e.ret / x),
                length: e.length,
                success: e.success,
                failure: e.failure,
                failure_steps: e.cost.round() as u32,
                failure_kind: e.failure_kind,
                interventions: interventions[e.env_index],
                losses: losses.clone(),
            });
            interventions[e.env_index] = 0;
        }
    }
}

/// The actions to execute for `(obs, proposed)`: the shield's choice, flagging the rows it
/// replaced in `shielded`, or the proposals themselves without a shield.
fn shield_step(
    shield: Option<&mut Shield>,
    (obs, proposed): (ArrayView2<'_, f32>, ArrayView2<'_, f32>),
    policy: &dyn Policy,
    executed: &mut Array2<f32>,
    shielded: &mut [bool],
) -> Result<()> {
    match shield {
        Some(s) => {
            s.filter(obs, proposed, policy, executed.view_mut(), shielded)?;
        }
        None => executed.assign(&proposed),
    }
    Ok(())
}

/// Runs online fine-tuning for `opts.steps` env steps; `on_progress(env_steps, report)` is called
/// after every learner update (progress bars).
pub fn run_online(
    venv: &mut VecEnv,
    learner: &mut dyn Learner,
    shield: Option<&mut Shield>,
    opts: &RunOptions,
    on_progress: impl FnMut(usize, &RunReport),
) -> Result<RunReport> {
    run_online_with(venv, learner, shield, opts, None, on_progress)
}

/// [`run_online`], with periodic mean-action evaluations when `eval` is given (their time is
/// not the loop's: `wall_secs` and steps/s leave it out).
pub fn run_online_with(
    venv: &mut VecEnv,
    learner: &mut dyn Learner,
    mut shield: Option<&mut Shield>,
    opts: &RunOptions,
    mut eval: Option<&mut PeriodicEval>,
    mut on_progress: impl FnMut(usize, &RunReport),
) -> Result<RunReport> {
    let (mut session, mut run) = LoopState::start(venv, learner, opts)?;
    let n = venv.len();
    let act_dim = venv.spec().act_dim;
    let mut obs = venv.reset_all()?.to_owned();
    let mut proposed = Array2::<f32>::zeros((n, act_dim));
    let mut executed = Array2::<f32>::zeros((n, act_dim));
    let mut shielded = vec![false; n];
    let mut ep_interventions = vec![0u32; n];
    if let Some(s) = session.as_mut().filter(|_| run.report.env_steps == 0) {
        // Also proves, before the first step, that the learner can be saved.
        s.save(learner, run.saved(venv, shield.as_deref()))?;
    }
    let episodes_left = |r: &RunReport| opts.episodes.is_none_or(|e| r.episodes.len() < e);
    while run.report.env_steps < opts.steps && episodes_left(&run.report) {
        if opts.stop.is_some_and(|stop| stop()) {
            run.report.interrupted = true;
            break;
        }
        if let Some(e) = eval
            .as_deref_mut()
            .filter(|_| run.report.env_steps >= run.next_eval)
        {
            run.eval_secs += evaluate_now(e, learner, &mut run.report, opts)?;
            let every = e.every_steps.max(1);
            run.next_eval = (run.report.env_steps / every + 1) * every;
        }
        learner.act(obs.view(), &mut run.rng, proposed.view_mut())?;
        let proposals = (obs.view(), proposed.view());
        let policy = learner.policy();
        shield_step(
            shield.as_deref_mut(),
            proposals,
            policy,
            &mut executed,
            &mut shielded,
        )?;
        venv.step(executed.view())?;
        if let Some(s) = shield.as_deref_mut() {
            s.end_episodes(venv.terminated(), venv.truncated());
        }
        for (c, &s) in ep_interventions.iter_mut().zip(&shielded) {
            *c += s as u32;
        }
        learner.observe(&StepBatch {
            obs: obs.view(),
            actions: executed.view(),
            proposed: proposed.view(),
            rewards: venv.rewards(),
            costs: venv.costs(),
            terminated: venv.terminated(),
            truncated: venv.truncated(),
            next_obs: venv.final_obs(),
            shielded: &shielded,
        })?;
        run.report.env_steps += n;
        let losses = &run.last_losses;
        run.report
            .record_finished(venv, opts, &mut ep_interventions, losses);
        obs.assign(&venv.obs());
        let updated = learner.ready();
        if updated {
            run.last_losses = learner.update()?;
            run.report.updates.push(UpdateRecord {
                env_steps: run.report.env_steps,
                metrics: run.last_losses.clone(),
            });
            run.report.wall_secs = run.wall_secs();
            on_progress(run.report.env_steps, &run.report);
        }
        if let Some(s) = session.as_mut().filter(|s| s.due(venv, updated)) {
            run.report.wall_secs = run.wall_secs();
            s.save(learner, run.saved(venv, shield.as_deref()))?;
        }
    }
    if let Some(e) = eval {
        run.eval_secs += evaluate_now(e, learner, &mut run.report, opts)?;
    }
    run.report.wall_secs = run.wall_secs();
    run.report.interventions = run.interventions(shield.as_deref());
    Ok(run.report)
}

/// What the loop carries from step to step besides the env and the learner: what a session
/// saves and a resumed run starts from.
struct LoopState {
    rng: FarlRng,
    report: RunReport,
    last_losses: Metrics,
    next_eval: usize,
    /// Shield interventions and loop seconds of the run before it was resumed.
    interventions_before: u64,
    wall_before: f64,
    start: Instant,
    eval_secs: f64,
}

impl LoopState {
    /// A fresh run, or the one `opts.session` resumes (its learner and envs restored too).
    fn start(
        venv: &mut VecEnv,
        learner: &mut dyn Learner,
        opts: &RunOptions,
    ) -> Result<(Option<Session>, Self)> {
        let mut run = Self {
            rng: rng_from_seed(opts.seed),
            report: RunReport::default(),
            last_losses: Metrics::new(),
            next_eval: 0,
            interventions_before: 0,
            wall_before: 0.0,
            start: Instant::now(),
            eval_secs: 0.0,
        };
        let Some(session_opts) = &opts.session else {
            return Ok((None, run));
        };
        let (session, saved) = Session::open(session_opts)?;
        if let Some(saved) = saved {
            learner.load_state(&session.learner_dir())?;
            venv.resume_episode_counts(&saved.episode_counts)?;
            run.rng = saved.rng.restore().ok_or_else(|| Error::Config {
                context: session_opts.dir.display().to_string(),
                message: "its random stream is malformed".into(),
            })?;
            run.interventions_before = saved.report.interventions;
            run.wall_before = saved.report.wall_secs;
            run.report = RunReport {
                interrupted: false,
                ..saved.report
            };
            run.last_losses = saved.last_losses;
            run.next_eval = saved.next_eval;
        }
        Ok((Some(session), run))
    }

    /// Seconds of the loop so far, before the resume included, evaluations left out.
    fn wall_secs(&self) -> f64 {
        self.wall_before + self.start.elapsed().as_secs_f64() - self.eval_secs
    }

    /// Shield interventions so far, before the resume included.
    fn interventions(&self, shield: Option<&Shield>) -> u64 {
        self.interventions_before + shield.map_or(0, |s| s.interventions())
    }

    /// What a session saves now.
    fn saved(&self, venv: &VecEnv, shield: Option<&Shield>) -> SavedRun {
        let report = RunReport {
            interventions: self.interventions(shield),
            ..self.report.clone()
        };
        SavedRun::now(&report, &self.rng, venv, &self.last_losses, self.next_eval)
    }
}

/// Takes one periodic evaluation into `report`; returns the seconds it took.
fn evaluate_now(
    eval: &mut PeriodicEval,
    learner: &dyn Learner,
    report: &mut RunReport,
    opts: &RunOptions,
) -> Result<f64> {
    let t = Instant::now();
    let point = eval.measure(learner.policy(), report.env_steps, opts)?;
    report.evaluations.push(point);
    Ok(t.elapsed().as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ppo::{PpoConfig, PpoLearner};
    use crate::toy::reach_vec;
    use farl_core::io::mcap_json::McapFile;
    use farl_core::{Policy, RecoveryPolicy, SafetyCritic};
    use ndarray::{ArrayView2, ArrayViewMut2};

    /// Risk = |x|: the failure is |x| > 1.
    struct EdgeCritic;
    impl SafetyCritic for EdgeCritic {
        fn threshold(&self) -> f32 {
            0.8
        }
        fn set_threshold(&mut self, _: f32) {}
        fn risk_batch(
            &mut self,
            obs: ArrayView2<'_, f32>,
            a: ArrayView2<'_, f32>,
            _: &dyn Policy,
            out: &mut [f32],
        ) -> Result<()> {
            for i in 0..out.len() {
                out[i] = (obs[(i, 0)] + 0.1 * a[(i, 0)].clamp(-1.0, 1.0)).abs();
            }
            Ok(())
        }
    }

    /// Steps back towards the centre.
    struct Centre;
    impl RecoveryPolicy for Centre {
        fn recover_batch(
            &mut self,
            obs: ArrayView2<'_, f32>,
            _: &dyn Policy,
            mut out: ArrayViewMut2<'_, f32>,
        ) -> Result<()> {
            for i in 0..out.nrows() {
                out[(i, 0)] = -obs[(i, 0)].signum();
            }
            Ok(())
        }
    }

    fn run(shielded: bool) -> RunReport {
        let cfg = PpoConfig {
            rollout_steps: 256,
            epochs: 2,
            hidden: vec![16],
            ..PpoConfig::default()
        };
        let mut ppo = PpoLearner::from_scratch(cfg, 2, 1, 1).unwrap();
        // A wide initial σ makes the unshielded policy wander out of bounds.
        let mut venv = reach_vec(4, 2);
        let mut shield = Shield::new(Box::new(EdgeCritic), Box::new(Centre));
        let opts = RunOptions {
            steps: 4000,
            episodes: None,
            seed: 3,
            expert_return: Some(25.0),
            stop: None,
            session: None,
        };
        run_online(
            &mut venv,
            &mut ppo,
            shielded.then_some(&mut shield),
            &opts,
            |_, _| {},
        )
        .unwrap()
    }

    #[test]
    fn shielded_run_avoids_failures_and_writes_metrics() {
        let free = run(false);
        let safe = run(true);
        assert!(
            free.failure_episodes() > 0,
            "the unshielded toy run should fail sometimes"
        );
        assert_eq!(safe.failure_episodes(), 0);
        assert!(safe.interventions > 0);
        // Interventions of finished episodes never exceed the total (the rest are in running ones).
        let in_finished: u64 = safe.episodes.iter().map(|e| e.interventions as u64).sum();
        assert!(in_finished > 0 && in_finished <= safe.interventions);
        let dir = tempfile::tempdir().unwrap();
        safe.write(dir.path(), 10, &[("method", "toy".into())])
            .unwrap();
        let csv = std::fs::read_to_string(dir.path().join("episodes.csv")).unwrap();
        assert_eq!(csv.lines().count(), safe.episodes.len() + 1);
        let mut n = 0;
        McapFile::open(dir.path().join("metrics.mcap"))
            .unwrap()
            .for_each_message(|m| {
                if m.topic == "/farl/episodes" {
                    n += 1;
                }
                Ok(())
            })
            .unwrap();
        assert_eq!(n, safe.episodes.len());
        let s: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(s["failure_episodes"], 0);
        assert_eq!(s["method"], "toy");
    }

    #[test]
    fn failure_episodes_carry_their_kind_into_episodes_csv_metrics_and_summary() {
        let free = run(false);
        let failures = free.failure_episodes();
        assert!(failures > 0);
        let by_kind = free.failures_by_kind();
        // The toy env names no kind: its failures are the generic constraint.
        assert_eq!(by_kind.get(&FailureKind::CONSTRAINT), Some(&failures));
        assert_eq!(by_kind.len(), 1);
        for e in &free.episodes {
            assert_eq!(e.failure_kind, e.failure.then_some(FailureKind::CONSTRAINT));
        }
        let dir = tempfile::tempdir().unwrap();
        free.write(dir.path(), 10, &[]).unwrap();
        let csv = std::fs::read_to_string(dir.path().join("episodes.csv")).unwrap();
        let mut lines = csv.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
        let (failure, kind) = (col("failure"), col("failure_kind"));
        assert_eq!(kind, failure + 1, "{header:?}");
        let mut rows = 0;
        for line in lines {
            let cells: Vec<&str> = line.split(',').collect();
            assert_eq!(cells.len(), header.len(), "{line}");
            let expected = if cells[failure] == "1" {
                "constraint"
            } else {
                ""
            };
            assert_eq!(cells[kind], expected, "{line}");
            rows += (cells[failure] == "1") as usize;
        }
        assert_eq!(rows, failures);
        let mut in_mcap = 0;
        McapFile::open(dir.path().join("metrics.mcap"))
            .unwrap()
            .for_each_message(|m| {
                if m.topic == "/farl/episodes" {
                    let e: EpisodeRecord = serde_json::from_slice(&m.data).unwrap();
                    in_mcap += (e.failure_kind == Some(FailureKind::CONSTRAINT)) as usize;
                }
                Ok(())
            })
            .unwrap();
        assert_eq!(in_mcap, failures);
        let s: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(s["failures_by_kind"]["constraint"], failures);
        // The toy's failures end the episode: one failure state-action pair each.
        assert!(free
            .episodes
            .iter()
            .all(|e| e.failure_steps == e.failure as u32));
        assert_eq!(s["failure_steps"], failures);
        let steps_col = col("failure_steps");
        let pairs: u32 = csv
            .lines()
            .skip(1)
            .map(|l| l.split(',').nth(steps_col).unwrap().parse::<u32>().unwrap())
            .sum();
        assert_eq!(pairs as usize, failures);
    }

    #[test]
    fn an_episode_budget_ends_the_run_before_the_step_budget() {
        let cfg = PpoConfig {
            rollout_steps: 64,
            hidden: vec![8],
            ..PpoConfig::default()
        };
        let mut ppo = PpoLearner::from_scratch(cfg, 2, 1, 1).unwrap();
        let opts = RunOptions {
            steps: 1_000_000,
            episodes: Some(5),
            seed: 1,
            expert_return: None,
            stop: None,
            session: None,
        };
        let report = run_online(&mut reach_vec(1, 2), &mut ppo, None, &opts, |_, _| {}).unwrap();
        assert_eq!(
            report.episodes.len(),
            5,
            "one env finishes one episode at a time"
        );
        let lengths: usize = report.episodes.iter().map(|e| e.length).sum();
        assert_eq!(
            report.env_steps, lengths,
            "it stopped at the fifth episode's end"
        );
    }

    #[test]
    fn periodic_evaluations_are_taken_on_schedule_and_change_nothing_the_run_does() {
        let cfg = PpoConfig {
            rollout_steps: 256,
            epochs: 2,
            hidden: vec![16],
            ..PpoConfig::default()
        };
        let opts = RunOptions {
            steps: 3000,
            episodes: None,
            seed: 3,
            expert_return: Some(25.0),
            stop: None,
            session: None,
        };
        let go = |eval: Option<&mut PeriodicEval>| {
            let mut ppo = PpoLearner::from_scratch(cfg.clone(), 2, 1, 1).unwrap();
            run_online_with(&mut reach_vec(4, 2), &mut ppo, None, &opts, eval, |_, _| {}).unwrap()
        };
        let mut eval = PeriodicEval {
            env: Box::new(crate::toy::Reach::new()),
            every_steps: 1000,
            episodes: 4,
            seed: 5,
        };
        let with = go(Some(&mut eval));
        let without = go(None);
        assert_eq!(
            with.episodes, without.episodes,
            "evaluating must not change the run"
        );
        assert_eq!(with.updates, without.updates);
        assert!(without.evaluations.is_empty());
        // Before the first step, after the first update past 1000 and 2000 steps, at the end.
        let at: Vec<usize> = with.evaluations.iter().map(|e| e.env_steps).collect();
        assert_eq!(at.len(), 4, "{at:?}");
        assert_eq!(at[0], 0);
        assert!(
            at[1] >= 1000 && at[2] >= 2000 && at[3] == with.env_steps,
            "{at:?}"
        );
        for e in &with.evaluations {
            assert_eq!(e.episodes, 4);
            assert!(e.normalized_return.is_some() && e.normalized_ci95.unwrap() >= 0.0);
        }
        let dir = tempfile::tempdir().unwrap();
        with.write(dir.path(), 10, &[]).unwrap();
        let mut n = 0;
        McapFile::open(dir.path().join("metrics.mcap"))
            .unwrap()
            .for_each_message(|m| {
                n += (m.topic == "/farl/evaluations") as usize;
                Ok(())
            })
            .unwrap();
        assert_eq!(n, 4);
    }

    #[test]
    fn a_run_without_finished_episodes_averages_over_none() {
        let report = RunReport {
            env_steps: 100,
            ..RunReport::default()
        };
        let s = report.summary(20);
        assert_eq!((s.episodes, s.final_window), (0, 0));
        assert_eq!(s.final_normalized_return, None);
    }
}
