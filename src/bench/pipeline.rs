//! The orchestration of `farl bench`: per task, the preparation stages (collect the demo kinds,
//! pre-train) in order, then one fine-tune-and-evaluate cell per method × seed, then the report.
//!
//! - **What a stage does** comes from a [`Stages`] table (the real one wires farl-envs and
//!   farl-algos); this module only orders, resumes, parallelises and reports progress.
//! - **Resumable:** a preparation stage is finished when its folder holds a completion marker
//!   ([`MARKER`]) written atomically after the stage returned; a cell is finished when its run file
//!   exists (also written atomically). A stage folder without its marker is a leftover of a killed
//!   run: it is emptied and the stage redone.
//! - **Parallel:** `jobs` workers take the first job whose dependencies are done, so two tasks
//!   prepare side by side and a task's cells run side by side once it is prepared.
//! - **Progress:** one bar over all jobs weighted by their cost (env steps or an equivalent), with
//!   an ETA, plus one line per running job; a plain log line per finished job for non-terminals.

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

use farl_algos::learned_recovery::LearnedRecoveryConfig;
use farl_algos::pretrain::PretrainConfig;
use farl_algos::task_policy::UniO4TaskConfig;
use farl_algos::uni_o4::UniO4Config;
use farl_algos::world_model_critic::WorldModelCriticConfig;
use farl_core::PluginRef;
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde::{Deserialize, Serialize};

use super::results::{cell_dir, RunResult};
use super::BenchError;

/// Name of the completion marker inside a finished preparation stage's folder.
pub const MARKER: &str = ".done";

/// File recording the settings a bench folder was started with, and its FailureBench version
/// (key [`VERSION_KEY`]).
pub const SETTINGS_FILE: &str = "bench.json";

/// Key of [`SETTINGS_FILE`] holding the FailureBench version the folder was started under
/// ([`farl_envs::FAILUREBENCH_VERSION`]; a file without it is version 1).
pub const VERSION_KEY: &str = "failurebench_version";

/// Error type stages return; the orchestrator wraps it with the stage's name.
pub type StageError = Box<dyn std::error::Error + Send + Sync>;

/// The presets of `--profile`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Profile {
    /// Small budgets: every stage for real, minutes per task on 2 cores (`farl run`).
    Quick,
    /// The paper's budgets (10⁶ fine-tuning steps, three seeds).
    Paper,
}

impl FromStr for Profile {
    type Err = BenchError;
    fn from_str(s: &str) -> Result<Self, BenchError> {
        match s {
            "quick" => Ok(Profile::Quick),
            "paper" => Ok(Profile::Paper),
            other => Err(BenchError::Unknown {
                what: "profile",
                name: other.to_string(),
                known: vec!["quick".into(), "paper".into()],
            }),
        }
    }
}

/// Budgets and sizes the stages use. Everything that changes a stage's output is here, so a bench
/// folder records it and refuses to resume with different values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileSettings {
    /// Online fine-tuning env steps per run.
    pub steps: u64,
    /// Task demonstrations (episodes of the noisy expert).
    pub task_demos: usize,
    /// Recovery demonstrations (episodes from near-failure states).
    pub recovery_demos: usize,
    /// The offline phase: Uni-O4 budgets of the task and recovery policies, failure demos from
    /// the pre-trained policy, the world model (farl-algos' own config, recorded whole).
    pub pretrain: PretrainConfig,
    /// Evaluation episodes before and after fine-tuning, and of each periodic evaluation.
    pub eval_episodes: usize,
    /// Evaluates the policy's mean action every this many online steps during fine-tuning, on
    /// an env of its own and outside the step budget (0: never; default 0 quick, 100000 paper).
    #[serde(default)]
    pub eval_every: u64,
    /// Parallel envs of the online rollouts.
    pub num_envs: usize,
    /// Master seed of data collection and pre-training.
    pub data_seed: u64,
}

impl ProfileSettings {
    /// Refuses budgets that would run wrong or not at all, naming the key and the range.
    pub fn validate(&self) -> Result<(), BenchError> {
        use farl_core::validate::{Checker, MAX_COUNT};
        let c = Checker::new("bench settings");
        c.count("steps", self.steps as usize, 1, MAX_COUNT)?;
        c.count("task_demos", self.task_demos, 1, 1_000_000)?;
        c.count("recovery_demos", self.recovery_demos, 1, 1_000_000)?;
        c.count("eval_episodes", self.eval_episodes, 1, 100_000)?;
        if self.eval_every > 0 {
            c.count("eval_every", self.eval_every as usize, 1, MAX_COUNT)?;
        }
        c.count("num_envs", self.num_envs, 1, 1024)?;
        Ok(self.pretrain.validate()?)
    }

    /// The preset of `profile`.
    pub fn preset(profile: Profile) -> Self {
        match profile {
            Profile::Quick => Self {
                steps: 20_000,
                task_demos: farl_envs::demos::TASK_DEMO_EPISODES,
                recovery_demos: 120,
                // farl-algos' default budgets. Cutting them further saves little (the whole offline
                // phase is about 9 minutes on one core) and costs what the comparison needs: at a
                // third of them the task policy reached a normalised 61 instead of 91 and the
                // world-model critic's held-out ROC-AUC fell to 0.73 (bounded-push).
                pretrain: PretrainConfig::default(),
                // Enough to resolve about 5 normalised points (10 episodes read ±5 apart on the
                // same policy).
                eval_episodes: 50,
                eval_every: 0,
                num_envs: 4,
                data_seed: 0,
            },
            // The paper's Experimental Setup.
            Profile::Paper => Self {
                steps: 1_000_000,
                task_demos: farl_envs::demos::TASK_DEMO_EPISODES,
                recovery_demos: 120,
                pretrain: PretrainConfig::default(),
                eval_episodes: 50,
                eval_every: 100_000,
                num_envs: 8,
                data_seed: 0,
            },
        }
    }

    /// Budgets so small that the numbers mean nothing: for tests that check the pipeline's
    /// wiring end to end (demos, pre-training, fine-tuning, report) in seconds.
    pub fn smoke() -> Self {
        let mut s = Self::preset(Profile::Quick);
        s.steps = 2_048;
        s.task_demos = 2;
        s.recovery_demos = 4;
        s.eval_episodes = 2;
        s.num_envs = 4;
        let tiny = |recipe: UniO4Config| UniO4Config {
            members: 2,
            value_steps: 20,
            q_steps: 20,
            bc_steps: 20,
            dyn_steps: 10,
            improve_steps: 0,
            ..recipe
        };
        let mut task_policy = UniO4TaskConfig::default();
        task_policy.recipe = tiny(task_policy.recipe);
        task_policy.handover_eval_episodes = 2;
        let world_model = WorldModelCriticConfig {
            steps: 20,
            ..WorldModelCriticConfig::default()
        };
        let learned = LearnedRecoveryConfig {
            uni_o4: tiny(UniO4Config::default()),
        };
        s.pretrain.task_policy = section("uni-o4", &task_policy);
        s.pretrain.critics = vec![
            section("world-model", &world_model),
            PluginRef::named("q-safe"),
        ];
        s.pretrain.recoveries = vec![section("learned", &learned), PluginRef::named("mppi")];
        s.pretrain.failure_transitions = 2_000;
        s.pretrain.critic_eval_transitions = 2_000;
        s.pretrain.eval_episodes = 2;
        s
    }

    /// Seeds per method of `profile` when `--seeds` is not given.
    pub fn default_seeds(profile: Profile) -> u64 {
        match profile {
            Profile::Quick => 2,
            Profile::Paper => 3,
        }
    }
}

/// A plugin section holding a typed config.
fn section<T: Serialize>(name: &str, cfg: &T) -> PluginRef {
    PluginRef::with_config(name, cfg).expect("farl's plugin configs are TOML tables")
}

/// What one `farl bench` invocation does.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// Tasks, in order.
    pub tasks: Vec<String>,
    /// Methods fine-tuned on every task.
    pub methods: Vec<String>,
    /// Seed indices of every method.
    pub seeds: Vec<u64>,
    /// Budgets and sizes.
    pub settings: ProfileSettings,
    /// Jobs run at once.
    pub jobs: usize,
    /// Which part of the work to do.
    pub only: Only,
}

/// Which jobs of a plan run (for cluster sweeps, where each array task does one part).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Only {
    /// Everything, then the report.
    All,
    /// Only the preparation stages of the plan's tasks.
    Prepare,
    /// The plan's cells and whatever preparation they still need; no report.
    Cells,
}

/// Context of a preparation stage.
pub struct TaskCtx<'a> {
    /// Task name.
    pub task: &'a str,
    /// Budgets and sizes.
    pub settings: &'a ProfileSettings,
    /// `DIR/work/<task>`: each stage's folder is `work_dir/<stage>`.
    pub work_dir: PathBuf,
}

impl TaskCtx<'_> {
    /// The folder of stage `name` of this task (inputs of later stages are read from here).
    pub fn stage_dir(&self, name: &str) -> PathBuf {
        self.work_dir.join(name)
    }
}

/// Context of one fine-tune-and-evaluate cell.
pub struct CellCtx<'a> {
    /// Task name.
    pub task: &'a str,
    /// Method name.
    pub method: &'a str,
    /// Seed index.
    pub seed: u64,
    /// Budgets and sizes.
    pub settings: &'a ProfileSettings,
    /// The task's preparation folders.
    pub prepared: TaskCtx<'a>,
    /// The cell's own folder (logs such as `metrics.mcap`); its `result.json` is written by the
    /// orchestrator from the returned [`RunResult`].
    pub out_dir: PathBuf,
}

/// Reports a running job's progress in its cost units (see [`Stages::prepare_cost`]).
pub struct Progress {
    bar: ProgressBar,
    total: ProgressBar,
    done: Mutex<u64>,
    cost: u64,
}

impl Progress {
    /// Adds `units` of work done (clamped to the job's announced cost).
    pub fn advance(&self, units: u64) {
        let mut done = self.done.lock().expect("progress lock");
        let add = units.min(self.cost.saturating_sub(*done));
        *done += add;
        self.bar.inc(add);
        self.total.inc(add);
    }
    /// A short status line for the job (e.g. `return 312.5`).
    pub fn message(&self, msg: impl Into<String>) {
        self.bar.set_message(msg.into());
    }
    fn finish(&self) {
        let rest = self
            .cost
            .saturating_sub(*self.done.lock().expect("progress lock"));
        self.advance(rest);
    }
}

/// The stage table the orchestrator runs: what each stage does, for real.
pub trait Stages: Sync {
    /// The names of the per-task preparation stages, in the order they run (each may read the
    /// folders of the ones before it).
    fn prepare_stages(&self) -> Vec<&'static str>;
    /// The methods this table can fine-tune.
    fn methods(&self) -> Vec<String>;
    /// Expected cost of a preparation stage in env-step equivalents (for the ETA only).
    fn prepare_cost(&self, stage: &str, settings: &ProfileSettings) -> u64;
    /// Runs preparation stage `stage`, writing into `ctx.stage_dir(stage)` (created and empty).
    fn prepare(
        &self,
        stage: &str,
        ctx: &TaskCtx<'_>,
        progress: &Progress,
    ) -> Result<(), StageError>;
    /// Fine-tunes `cell.method` from the prepared task and evaluates it; reports env steps.
    fn finetune(&self, cell: &CellCtx<'_>, progress: &Progress) -> Result<RunResult, StageError>;
}

/// What a pipeline run did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Summary {
    /// Jobs run now.
    pub ran: Vec<String>,
    /// Jobs found finished and skipped.
    pub skipped: Vec<String>,
    /// Jobs that failed, with their error.
    pub failed: Vec<(String, String)>,
    /// Jobs not run because a job they need failed.
    pub blocked: Vec<String>,
}

#[derive(Clone, Debug)]
enum JobKind {
    Prepare {
        task: usize,
        stage: &'static str,
    },
    Cell {
        task: usize,
        method: usize,
        seed: u64,
    },
}

struct Job {
    name: String,
    kind: JobKind,
    deps: Vec<usize>,
    cost: u64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum State {
    Pending,
    Running,
    Done,
    Failed,
    Blocked,
}

/// Runs `plan` in `dir` with `stages`, then (for [`Only::All`]) writes the report. Jobs already
/// finished are skipped. Failures of one task do not stop the others; they are returned as an
/// error once everything that could run has run.
pub fn run(
    dir: &Path,
    plan: &Plan,
    stages: &dyn Stages,
    show_progress: bool,
) -> Result<Summary, BenchError> {
    check_plan(plan, stages)?;
    record_settings(dir, &plan.settings)?;
    let jobs = job_graph(plan, stages);
    let scheduler = Scheduler::new(dir, plan, jobs, show_progress);
    let workers = plan.jobs.max(1).min(scheduler.jobs.len().max(1));
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| scheduler.work(stages));
        }
    });
    scheduler.total.finish_and_clear();
    let (_, summary) = scheduler.shared.into_inner().expect("scheduler lock");
    if let Some((stage, msg)) = summary.failed.first() {
        let more = match summary.failed.len() {
            1 => String::new(),
            n => format!(" (and {} more failed jobs)", n - 1),
        };
        return Err(BenchError::Stage {
            stage: stage.clone(),
            source: format!("{msg}{more}").into(),
        });
    }
    if plan.only == Only::All {
        super::write_report(dir)?;
    }
    Ok(summary)
}

/// The job graph: each task's preparation chain, then its cells depending on the chain's end.
fn job_graph(plan: &Plan, stages: &dyn Stages) -> Vec<Job> {
    let mut jobs: Vec<Job> = Vec::new();
    for (ti, task) in plan.tasks.iter().enumerate() {
        let mut prev: Option<usize> = None;
        for stage in stages.prepare_stages() {
            jobs.push(Job {
                name: format!("{task}/{stage}"),
                kind: JobKind::Prepare { task: ti, stage },
                deps: prev.into_iter().collect(),
                cost: stages.prepare_cost(stage, &plan.settings).max(1),
            });
            prev = Some(jobs.len() - 1);
        }
        if plan.only == Only::Prepare {
            continue;
        }
        for (mi, method) in plan.methods.iter().enumerate() {
            for &seed in &plan.seeds {
                jobs.push(Job {
                    name: format!("{task}/{method}/seed-{seed}"),
                    kind: JobKind::Cell {
                        task: ti,
                        method: mi,
                        seed,
                    },
                    deps: prev.into_iter().collect(),
                    cost: plan.settings.steps.max(1),
                });
            }
        }
    }
    jobs
}

/// The workers' shared view of a run: the jobs, their states, the progress display.
struct Scheduler<'a> {
    dir: &'a Path,
    plan: &'a Plan,
    jobs: Vec<Job>,
    shared: Mutex<(Vec<State>, Summary)>,
    wake: Condvar,
    mp: MultiProgress,
    total: ProgressBar,
    started: Instant,
    show_progress: bool,
}

impl<'a> Scheduler<'a> {
    /// The jobs of `plan` with those already finished in `dir` marked done.
    fn new(dir: &'a Path, plan: &'a Plan, jobs: Vec<Job>, show_progress: bool) -> Self {
        let mp = if show_progress {
            MultiProgress::new()
        } else {
            MultiProgress::with_draw_target(ProgressDrawTarget::hidden())
        };
        let total = mp.add(ProgressBar::new(jobs.iter().map(|j| j.cost).sum()));
        total.set_style(
            ProgressStyle::with_template(
                "{prefix:.bold} [{elapsed_precise}] [{wide_bar:.cyan/blue}] {percent:>3}%  ETA {eta_precise}  {msg}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        total.set_prefix("farl bench");
        let mut states = vec![State::Pending; jobs.len()];
        let mut summary = Summary::default();
        for (i, job) in jobs.iter().enumerate() {
            if is_finished(dir, plan, job) {
                states[i] = State::Done;
                total.inc(job.cost);
                summary.skipped.push(job.name.clone());
            }
        }
        let done = summary.skipped.len();
        total.set_message(format!("{done} of {} jobs already done", jobs.len()));
        if show_progress && done > 0 {
            let _ = mp.println(format!(
                "resuming {}: {done} of {} jobs already finished",
                dir.display(),
                jobs.len()
            ));
        }
        Self {
            dir,
            plan,
            jobs,
            shared: Mutex::new((states, summary)),
            wake: Condvar::new(),
            mp,
            total,
            started: Instant::now(),
            show_progress,
        }
    }

    /// One worker: takes the first job whose dependencies are done until none is left.
    fn work(&self, stages: &dyn Stages) {
        while let Some(i) = self.next_job() {
            let t0 = Instant::now();
            let outcome = self.run_with_bar(stages, &self.jobs[i]);
            self.finish(i, outcome, t0.elapsed().as_secs_f64());
        }
        self.wake.notify_all();
    }

    /// The next job ready to run (marked running), waiting while others may unblock one.
    fn next_job(&self) -> Option<usize> {
        let mut guard = self.shared.lock().expect("scheduler lock");
        loop {
            let (states, summary) = &mut *guard;
            propagate_failures(&self.jobs, states, summary);
            let ready = (0..self.jobs.len()).find(|&i| {
                states[i] == State::Pending
                    && self.jobs[i].deps.iter().all(|&d| states[d] == State::Done)
            });
            if let Some(i) = ready {
                states[i] = State::Running;
                return Some(i);
            }
            if !states.contains(&State::Running) {
                return None;
            }
            guard = self.wake.wait(guard).expect("scheduler lock");
        }
    }

    /// Runs `job` with a progress bar of its own.
    fn run_with_bar(&self, stages: &dyn Stages, job: &Job) -> Result<(), BenchError> {
        let bar = self.mp.add(ProgressBar::new(job.cost));
        bar.set_style(
            ProgressStyle::with_template("  {spinner} {prefix:<40} [{bar:25}] {percent:>3}% {msg}")
                .expect("valid template")
                .progress_chars("=> "),
        );
        bar.set_prefix(job.name.clone());
        bar.enable_steady_tick(Duration::from_millis(250));
        let progress = Progress {
            bar: bar.clone(),
            total: self.total.clone(),
            done: Mutex::new(0),
            cost: job.cost,
        };
        let outcome = run_job(self.dir, self.plan, stages, job, &progress);
        progress.finish();
        bar.finish_and_clear();
        self.mp.remove(&bar);
        outcome
    }

    /// Records job `i`'s outcome, prints its line and wakes the waiting workers.
    fn finish(&self, i: usize, outcome: Result<(), BenchError>, secs: f64) {
        let job = &self.jobs[i];
        let mut guard = self.shared.lock().expect("scheduler lock");
        let (states, summary) = &mut *guard;
        let verb = match outcome {
            Ok(()) => {
                states[i] = State::Done;
                summary.ran.push(job.name.clone());
                "finished"
            }
            Err(e) => {
                states[i] = State::Failed;
                summary.failed.push((job.name.clone(), error_chain(&e)));
                "FAILED"
            }
        };
        let finished = states.iter().filter(|s| **s == State::Done).count();
        let n = self.jobs.len();
        let line = format!(
            "[{finished}/{n}] {verb} {} in {secs:.1}s (elapsed {:.0}s)",
            job.name,
            self.started.elapsed().as_secs_f64()
        );
        self.total.set_message(format!("{finished}/{n} jobs"));
        if self.show_progress {
            if self.mp.is_hidden() {
                eprintln!("{line}");
            } else {
                let _ = self.mp.println(line);
            }
        }
        drop(guard);
        self.wake.notify_all();
    }
}

fn check_plan(plan: &Plan, stages: &dyn Stages) -> Result<(), BenchError> {
    plan.settings.validate()?;
    let known = stages.methods();
    for m in &plan.methods {
        if !known.contains(m) {
            return Err(BenchError::Unknown {
                what: "method",
                name: m.clone(),
                known,
            });
        }
    }
    for name in plan.tasks.iter().chain(&plan.methods) {
        if name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.') {
            return Err(BenchError::Unknown {
                what: "task or method name (plain names only)",
                name: name.clone(),
                known: vec![],
            });
        }
    }
    Ok(())
}

/// Writes the settings and the FailureBench version on first use; afterwards refuses a folder of
/// another FailureBench version ([`farl_core::Error::BenchmarkVersion`]) and different settings,
/// naming the first key that differs, since mixing versions or budgets in one folder would
/// silently mix results.
fn record_settings(dir: &Path, settings: &ProfileSettings) -> Result<(), BenchError> {
    let path = dir.join(SETTINGS_FILE);
    let mut now = serde_json::to_value(settings).expect("settings serialise");
    now[VERSION_KEY] = farl_envs::FAILUREBENCH_VERSION.into();
    if path.exists() {
        let text = std::fs::read_to_string(&path).map_err(|e| farl_core::Error::io(&path, e))?;
        let was: serde_json::Value = serde_json::from_str(&text).map_err(|e| BenchError::Json {
            path: path.clone(),
            source: e,
        })?;
        // A value that is not a version number is no version this build reads either.
        let version = was.get(VERSION_KEY).map(|v| {
            v.as_u64()
                .and_then(|v| u32::try_from(v).ok())
                .unwrap_or(u32::MAX)
        });
        if version != Some(farl_envs::FAILUREBENCH_VERSION) {
            return Err(farl_core::Error::BenchmarkVersion {
                path,
                benchmark: farl_envs::version::BENCHMARK.into(),
                found: version.unwrap_or(farl_envs::version::UNVERSIONED),
                expected: farl_envs::FAILUREBENCH_VERSION,
                remedy: "run the bench into a new --out folder".into(),
            }
            .into());
        }
        if let Some((key, old, new)) = first_difference("", &was, &now) {
            return Err(BenchError::SettingsChanged {
                dir: dir.to_path_buf(),
                key,
                was: old,
                now: new,
            });
        }
        return Ok(());
    }
    let text = serde_json::to_string_pretty(&now).expect("settings serialise");
    farl_core::io::write_atomic(&path, text.as_bytes())?;
    Ok(())
}

/// The first leaf where two JSON values differ, as (dotted key, old, new).
fn first_difference(
    prefix: &str,
    was: &serde_json::Value,
    now: &serde_json::Value,
) -> Option<(String, String, String)> {
    match (was.as_object(), now.as_object()) {
        (Some(a), Some(b)) => b.iter().find_map(|(k, v)| {
            let key = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}.{k}")
            };
            let old = a.get(k).unwrap_or(&serde_json::Value::Null);
            first_difference(&key, old, v)
        }),
        _ => (was != now).then(|| (prefix.to_string(), was.to_string(), now.to_string())),
    }
}

fn task_ctx<'a>(dir: &Path, plan: &'a Plan, task: usize) -> TaskCtx<'a> {
    TaskCtx {
        task: &plan.tasks[task],
        settings: &plan.settings,
        work_dir: dir.join("work").join(&plan.tasks[task]),
    }
}

fn is_finished(dir: &Path, plan: &Plan, job: &Job) -> bool {
    match job.kind {
        JobKind::Prepare { task, stage } => task_ctx(dir, plan, task)
            .stage_dir(stage)
            .join(MARKER)
            .is_file(),
        JobKind::Cell { task, method, seed } => {
            RunResult::path_in(dir, &plan.tasks[task], &plan.methods[method], seed).is_file()
        }
    }
}

/// Empties (or creates) a stage folder: whatever is there is a killed run's leftover.
fn fresh_dir(path: &Path) -> Result<(), BenchError> {
    if path.exists() {
        std::fs::remove_dir_all(path).map_err(|e| farl_core::Error::io(path, e))?;
    }
    std::fs::create_dir_all(path).map_err(|e| farl_core::Error::io(path, e))?;
    Ok(())
}

fn run_job(
    dir: &Path,
    plan: &Plan,
    stages: &dyn Stages,
    job: &Job,
    progress: &Progress,
) -> Result<(), BenchError> {
    let wrap = |e: StageError| BenchError::Stage {
        stage: job.name.clone(),
        source: e,
    };
    match job.kind {
        JobKind::Prepare { task, stage } => {
            let ctx = task_ctx(dir, plan, task);
            let out = ctx.stage_dir(stage);
            fresh_dir(&out)?;
            let t0 = Instant::now();
            stages.prepare(stage, &ctx, progress).map_err(wrap)?;
            let marker = serde_json::json!({
                "stage": stage,
                "task": ctx.task,
                "wall_time_s": t0.elapsed().as_secs_f64(),
            });
            farl_core::io::write_atomic(out.join(MARKER), marker.to_string().as_bytes())?;
        }
        JobKind::Cell { task, method, seed } => {
            let (t, m) = (&plan.tasks[task], &plan.methods[method]);
            let out_dir = cell_dir(dir, t, m, seed);
            fresh_dir(&out_dir)?;
            let cell = CellCtx {
                task: t,
                method: m,
                seed,
                settings: &plan.settings,
                prepared: task_ctx(dir, plan, task),
                out_dir,
            };
            let result = stages.finetune(&cell, progress).map_err(wrap)?;
            if (&result.task, &result.method, result.seed) != (t, m, seed) {
                return Err(BenchError::InvalidRun {
                    origin: job.name.clone(),
                    reason: format!(
                        "the stage returned the result of task `{}` method `{}` seed {}",
                        result.task, result.method, result.seed
                    ),
                });
            }
            result.write_in(dir)?;
        }
    }
    Ok(())
}

fn propagate_failures(jobs: &[Job], states: &mut [State], summary: &mut Summary) {
    // Jobs are in dependency order, so one forward pass reaches every descendant.
    for i in 0..jobs.len() {
        if states[i] == State::Pending
            && jobs[i]
                .deps
                .iter()
                .any(|&d| matches!(states[d], State::Failed | State::Blocked))
        {
            states[i] = State::Blocked;
            summary.blocked.push(jobs[i].name.clone());
        }
    }
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(inner) = src {
        let t = inner.to_string();
        if !s.contains(&t) {
            s.push_str(": ");
            s.push_str(&t);
        }
        src = inner.source();
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::results::{normalize_return, CurvePoint, RUN_FORMAT};
    use std::sync::atomic::{AtomicBool, Ordering};

    /// A stage table for testing the orchestrator itself: each preparation stage writes a file
    /// derived from the previous stage's file (so ordering is checked by content), and each cell
    /// builds its run result from values computed from its inputs. Calls are recorded.
    #[derive(Default)]
    struct Recorder {
        calls: Mutex<Vec<String>>,
        fail_stage: Mutex<Option<String>>,
        leave_partial: AtomicBool,
    }

    impl Recorder {
        fn calls(&self) -> Vec<String> {
            self.calls.lock().unwrap().clone()
        }
    }

    impl Stages for Recorder {
        fn prepare_stages(&self) -> Vec<&'static str> {
            vec!["collect", "pretrain"]
        }
        fn methods(&self) -> Vec<String> {
            vec!["farl".into(), "uni-o4".into()]
        }
        fn prepare_cost(&self, _: &str, s: &ProfileSettings) -> u64 {
            s.steps / 2
        }
        fn prepare(&self, stage: &str, ctx: &TaskCtx<'_>, p: &Progress) -> Result<(), StageError> {
            self.calls
                .lock()
                .unwrap()
                .push(format!("{}/{stage}", ctx.task));
            let out = ctx.stage_dir(stage);
            assert_eq!(std::fs::read_dir(&out)?.count(), 0, "stage folder is fresh");
            if self.leave_partial.load(Ordering::SeqCst) {
                std::fs::write(out.join("partial.bin"), b"half")?;
            }
            if self.fail_stage.lock().unwrap().as_deref() == Some(stage) {
                return Err(format!("{stage} broke").into());
            }
            let input = match stage {
                "collect" => ctx.task.to_string(),
                _ => std::fs::read_to_string(ctx.stage_dir("collect").join("data"))?,
            };
            std::fs::write(out.join("data"), format!("{input}+{stage}"))?;
            p.advance(1);
            Ok(())
        }
        fn finetune(&self, c: &CellCtx<'_>, p: &Progress) -> Result<RunResult, StageError> {
            let pre = std::fs::read_to_string(c.prepared.stage_dir("pretrain").join("data"))?;
            assert_eq!(pre, format!("{}+collect+pretrain", c.task));
            self.calls
                .lock()
                .unwrap()
                .push(format!("{}/{}/seed-{}", c.task, c.method, c.seed));
            std::fs::write(c.out_dir.join("log.txt"), "ok")?;
            p.advance(c.settings.steps);
            let failures = 3 + c.seed + if c.method == "farl" { 0 } else { 5 };
            Ok(RunResult {
                format: RUN_FORMAT,
                task: c.task.into(),
                method: c.method.into(),
                seed: c.seed,
                env_steps: c.settings.steps,
                episodes: 20,
                failure_episodes: failures,
                failures_by_kind: [(farl_core::FailureKind::CONSTRAINT, failures)].into(),
                benchmark_version: farl_envs::version::version_for(c.task),
                initial_return: 10.0,
                final_return: 20.0 + c.seed as f64,
                initial_normalized_return: normalize_return(10.0, 40.0),
                normalized_return: normalize_return(20.0 + c.seed as f64, 40.0),
                expert_return: 40.0,
                curve: vec![CurvePoint {
                    env_steps: c.settings.steps,
                    episode_return: 20.0,
                    normalized_return: 50.0,
                    cumulative_failure_episodes: failures,
                }],
                wall_time_s: 0.0,
                pretrain_interaction: Default::default(),
                pretrain_quality: None,
                command: Vec::new(),
                evaluations: Vec::new(),
                diagnostics: Vec::new(),
            })
        }
    }

    fn plan(jobs: usize) -> Plan {
        Plan {
            tasks: vec!["bounded-push".into(), "obstructed-push".into()],
            methods: vec!["farl".into(), "uni-o4".into()],
            seeds: vec![0, 1],
            settings: ProfileSettings {
                steps: 100,
                ..ProfileSettings::preset(Profile::Quick)
            },
            jobs,
            only: Only::All,
        }
    }

    #[test]
    fn runs_everything_in_dependency_order_then_resumes_without_redoing() {
        let dir = tempfile::tempdir().unwrap();
        let rec = Recorder::default();
        let s = run(dir.path(), &plan(2), &rec, false).unwrap();
        assert_eq!(s.ran.len(), 2 * 2 + 2 * 2 * 2);
        assert!(s.skipped.is_empty() && s.failed.is_empty());
        let calls = rec.calls();
        for task in ["bounded-push", "obstructed-push"] {
            let pos = |n: &str| calls.iter().position(|c| c == n).unwrap();
            assert!(pos(&format!("{task}/collect")) < pos(&format!("{task}/pretrain")));
            assert!(pos(&format!("{task}/pretrain")) < pos(&format!("{task}/farl/seed-0")));
        }
        for f in ["results.json", "report.md", "figures/failure-episodes.png"] {
            assert!(dir.path().join(f).is_file(), "{f} missing");
        }
        let v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join("results.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(
            v["tasks"]["obstructed-push"]["methods"]["uni-o4"]["failure_episodes"],
            serde_json::json!([8, 9])
        );

        let rec2 = Recorder::default();
        let s = run(dir.path(), &plan(1), &rec2, false).unwrap();
        assert!(rec2.calls().is_empty(), "{:?}", rec2.calls());
        assert_eq!(s.skipped.len(), 12);
    }

    #[test]
    fn a_killed_run_continues_and_partial_stages_are_redone() {
        let dir = tempfile::tempdir().unwrap();
        let rec = Recorder::default();
        *rec.fail_stage.lock().unwrap() = Some("pretrain".into());
        rec.leave_partial.store(true, Ordering::SeqCst);
        let err = run(dir.path(), &plan(2), &rec, false)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("pretrain broke") && err.contains("/pretrain"),
            "{err}"
        );
        // Both tasks collected; neither pretrain has a marker; no cell ran; no report.
        let calls = rec.calls();
        assert_eq!(calls.len(), 4, "{calls:?}");
        assert!(!dir.path().join("results.json").exists());
        let pre = dir.path().join("work/bounded-push/pretrain");
        assert!(pre.join("partial.bin").exists() && !pre.join(MARKER).exists());

        // One finished cell from "before the kill", and a cell folder with junk but no result.
        let rec2 = Recorder::default();
        run(dir.path(), &plan(1), &rec2, false).unwrap();
        let calls = rec2.calls();
        assert!(!calls.iter().any(|c| c.ends_with("/collect")), "{calls:?}");
        assert_eq!(calls.iter().filter(|c| c.ends_with("/pretrain")).count(), 2);
        assert!(
            !pre.join("partial.bin").exists(),
            "leftover removed before redoing"
        );

        let junk = cell_dir(dir.path(), "bounded-push", "farl", 1);
        std::fs::remove_file(junk.join("result.json")).unwrap();
        std::fs::write(junk.join("metrics.partial"), b"x").unwrap();
        let rec3 = Recorder::default();
        run(dir.path(), &plan(2), &rec3, false).unwrap();
        assert_eq!(rec3.calls(), vec!["bounded-push/farl/seed-1".to_string()]);
        assert!(!junk.join("metrics.partial").exists());
        assert!(junk.join("result.json").exists());
    }

    #[test]
    fn other_tasks_go_on_when_one_fails_and_failures_are_reported() {
        struct FailOne(Recorder);
        impl Stages for FailOne {
            fn prepare_stages(&self) -> Vec<&'static str> {
                self.0.prepare_stages()
            }
            fn methods(&self) -> Vec<String> {
                self.0.methods()
            }
            fn prepare_cost(&self, s: &str, p: &ProfileSettings) -> u64 {
                self.0.prepare_cost(s, p)
            }
            fn prepare(&self, st: &str, c: &TaskCtx<'_>, p: &Progress) -> Result<(), StageError> {
                if c.task == "obstructed-push" && st == "collect" {
                    return Err("vase fell over".into());
                }
                self.0.prepare(st, c, p)
            }
            fn finetune(&self, c: &CellCtx<'_>, p: &Progress) -> Result<RunResult, StageError> {
                self.0.finetune(c, p)
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let st = FailOne(Recorder::default());
        let err = run(dir.path(), &plan(2), &st, false)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("obstructed-push/collect") && err.contains("vase fell over"),
            "{err}"
        );
        assert_eq!(
            st.0.calls()
                .iter()
                .filter(|c| c.starts_with("bounded-push/"))
                .count(),
            2 + 4
        );
    }

    #[test]
    fn changed_settings_and_unknown_methods_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let rec = Recorder::default();
        let mut p = plan(1);
        p.only = Only::Prepare;
        let s = run(dir.path(), &p, &rec, false).unwrap();
        assert_eq!(s.ran.len(), 4);
        assert!(!dir.path().join("runs").exists());
        let w = p.settings.pretrain.failure_transitions;
        p.settings.pretrain.failure_transitions += 1;
        let err = run(dir.path(), &p, &rec, false).unwrap_err().to_string();
        let expected = format!("pretrain.failure_transitions = {w}, now {}", w + 1);
        assert!(err.contains(&expected), "{err}");
        p.settings.pretrain.failure_transitions -= 1;
        p.settings.steps = 200;
        let err = run(dir.path(), &p, &rec, false).unwrap_err().to_string();
        assert!(err.contains("steps = 100, now 200"), "{err}");
        let mut p = plan(1);
        p.methods.push("sac".into());
        let err = run(dir.path(), &p, &rec, false).unwrap_err().to_string();
        assert!(
            err.contains("unknown method `sac`") && err.contains("uni-o4"),
            "{err}"
        );
    }

    #[test]
    fn a_bench_folder_of_another_failurebench_version_is_not_resumed() {
        let dir = tempfile::tempdir().unwrap();
        let rec = Recorder::default();
        let mut p = plan(1);
        p.only = Only::Prepare;
        run(dir.path(), &p, &rec, false).unwrap();
        let path = dir.path().join(SETTINGS_FILE);
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(v[VERSION_KEY], farl_envs::FAILUREBENCH_VERSION);
        // Started before versions were recorded: version 1.
        v.as_object_mut().unwrap().remove(VERSION_KEY);
        std::fs::write(&path, v.to_string()).unwrap();
        let calls = rec.calls().len();
        let err = run(dir.path(), &p, &rec, false).unwrap_err();
        assert!(
            matches!(
                &err,
                BenchError::Core(farl_core::Error::BenchmarkVersion { found: 1, .. })
            ),
            "{err}"
        );
        assert!(
            err.to_string().contains(&format!(
                "bench.json: FailureBench version 1, this build is version {}",
                farl_envs::FAILUREBENCH_VERSION
            )),
            "{err}"
        );
        assert_eq!(rec.calls().len(), calls, "nothing ran");
    }

    #[test]
    fn a_sweep_split_like_the_slurm_arrays_aggregates_to_the_same_results() {
        let whole = tempfile::tempdir().unwrap();
        run(whole.path(), &plan(2), &Recorder::default(), false).unwrap();

        // The Slurm flow: one prepare job per task, one job per cell, then `--aggregate`.
        let split = tempfile::tempdir().unwrap();
        let full = plan(1);
        for task in &full.tasks {
            let p = Plan {
                tasks: vec![task.clone()],
                only: Only::Prepare,
                ..full.clone()
            };
            run(split.path(), &p, &Recorder::default(), false).unwrap();
        }
        for task in &full.tasks {
            for method in &full.methods {
                for &seed in &full.seeds {
                    let p = Plan {
                        tasks: vec![task.clone()],
                        methods: vec![method.clone()],
                        seeds: vec![seed],
                        only: Only::Cells,
                        ..full.clone()
                    };
                    let rec = Recorder::default();
                    run(split.path(), &p, &rec, false).unwrap();
                    // The task was prepared by its own job: a cell job only fine-tunes.
                    assert_eq!(rec.calls(), vec![format!("{task}/{method}/seed-{seed}")]);
                }
            }
        }
        assert!(
            !split.path().join("results.json").exists(),
            "cells do not aggregate"
        );
        let (res, _) = crate::bench::write_report(split.path()).unwrap();
        let read = |d: &Path| std::fs::read_to_string(d.join("results.json")).unwrap();
        assert_eq!(read(split.path()), read(whole.path()));
        assert_eq!(res.tasks.len(), 2);
    }

    #[test]
    fn profiles_parse_by_name() {
        assert_eq!("paper".parse::<Profile>().unwrap(), Profile::Paper);
        let err = "fast".parse::<Profile>().unwrap_err().to_string();
        assert!(err.contains("quick, paper"), "{err}");
        assert_eq!(ProfileSettings::preset(Profile::Paper).steps, 1_000_000);
    }
}
