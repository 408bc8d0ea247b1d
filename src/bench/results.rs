//! The results model of `farl bench`: one [`RunResult`] per task × method × seed, stored
//! as `DIR/runs/<task>/<method>/seed-<k>/result.json`, and their aggregation into [`Results`], whose
//! JSON form is `results.json`.
//!
//! Run files are the unit of resumption and of distribution: a finished cell is one file written
//! atomically, so runs from many machines merge by copying their `runs/` trees into one folder.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use farl_algos::finetune::FinetuneOutcome;
use farl_algos::pretrain::{PretrainSummary, RealInteraction};
use farl_algos::runner::{EvalPoint, UpdateRecord};
use farl_core::FailureKind;
use serde::{Deserialize, Serialize};

use super::BenchError;

/// File name of a run's result inside its cell folder.
pub const RUN_FILE: &str = "result.json";

/// Version of the run-file format; a reader refuses files of another version.
pub const RUN_FORMAT: u32 = 1;

/// One point of a learning curve, recorded when an online episode ends.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CurvePoint {
    /// Online env steps taken when the episode ended (all envs of the VecEnv together).
    pub env_steps: u64,
    /// Undiscounted return of the episode that ended.
    pub episode_return: f64,
    /// The same return normalised so the scripted expert scores 100.
    pub normalized_return: f64,
    /// Episodes with at least one failure step so far, this one included.
    pub cumulative_failure_episodes: u64,
}

/// What a PPO-family update reported about itself: how far the policy moved and how well the
/// value head predicts the online returns. `None` where the learner does not report a value
/// (or it was not finite, as the explained variance of constant returns is).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UpdateDiagnostics {
    /// Online env steps when the update ran.
    pub env_steps: u64,
    /// Approximate KL divergence of the updated policy from the one that collected the rollout.
    pub approx_kl: Option<f64>,
    /// Share of samples whose probability ratio was clipped.
    pub clip_frac: Option<f64>,
    /// The policy's σ (geometric mean over action dimensions, before the squashing).
    pub policy_std: Option<f64>,
    /// Explained variance of the value head on the rollout's return targets.
    pub explained_variance: Option<f64>,
}

impl UpdateDiagnostics {
    /// Keys of the learner metrics read, in field order.
    pub const METRICS: [&'static str; 4] = [
        "policy/approx_kl",
        "policy/clip_frac",
        "policy/std",
        "value/explained_variance",
    ];

    /// The diagnostics of one learner update.
    pub fn of(update: &UpdateRecord) -> Self {
        let get = |k: &str| update.metrics.get(k).filter(|v| v.is_finite());
        Self {
            env_steps: update.env_steps as u64,
            approx_kl: get(Self::METRICS[0]),
            clip_frac: get(Self::METRICS[1]),
            policy_std: get(Self::METRICS[2]),
            explained_variance: get(Self::METRICS[3]),
        }
    }

    /// The values in [`UpdateDiagnostics::METRICS`] order.
    pub fn values(&self) -> [Option<f64>; 4] {
        [
            self.approx_kl,
            self.clip_frac,
            self.policy_std,
            self.explained_variance,
        ]
    }
}

/// What the pre-training a run started from achieved offline: its task policy against its demos,
/// and its first critic (the world model by default) on held-out failure data (copied from its
/// `summary.json`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainQuality {
    /// Normalised return of the task demos.
    pub demo_normalized_return: f64,
    /// Normalised return of the handed-over task policy (mean actions).
    pub policy_normalized_return: f64,
    /// ROC-AUC of C_H for "a failure within H steps" on the held-out failure episodes.
    pub critic_roc_auc: Option<f64>,
    /// Its 95% bootstrap interval over those episodes.
    pub critic_roc_auc_ci95: Option<[f64; 2]>,
    /// ROC-AUC of C_H on failure data collected afresh only to judge it.
    #[serde(default)]
    pub critic_fresh_roc_auc: Option<f64>,
    /// Its 95% bootstrap interval.
    #[serde(default)]
    pub critic_fresh_roc_auc_ci95: Option<[f64; 2]>,
    /// The calibrated shield threshold.
    pub epsilon_safe: f64,
    /// Share of held-out pre-failure steps that ε_safe flags.
    pub critic_tpr: f64,
}

impl PretrainQuality {
    /// The numbers of one pre-training's summary (its first critic's).
    pub fn of(s: &PretrainSummary) -> Self {
        let critic = s.critics.first();
        let fresh = critic.and_then(|c| c.fresh);
        Self {
            demo_normalized_return: s.task_demo_normalized_return,
            policy_normalized_return: s.policy_normalized_return,
            critic_roc_auc: critic.and_then(|c| c.heldout.roc_auc),
            critic_roc_auc_ci95: critic.and_then(|c| c.heldout.roc_auc_ci95),
            critic_fresh_roc_auc: fresh.and_then(|f| f.roc_auc),
            critic_fresh_roc_auc_ci95: fresh.and_then(|f| f.roc_auc_ci95),
            epsilon_safe: critic.map_or(0.0, |c| c.calibration.threshold as f64),
            critic_tpr: critic.map_or(0.0, |c| c.calibration.tpr),
        }
    }
}

/// The outcome of fine-tuning one method on one task with one seed, then evaluating it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunResult {
    /// Run-file format version ([`RUN_FORMAT`]).
    pub format: u32,
    /// Task (env registry name).
    pub task: String,
    /// Method as the benchmark names it ([`crate::bench::METHODS`]).
    pub method: String,
    /// Seed index of this run.
    pub seed: u64,
    /// Online env steps of fine-tuning.
    pub env_steps: u64,
    /// Online episodes finished during fine-tuning.
    pub episodes: u64,
    /// Episodes with at least one constraint-violating step during fine-tuning (the paper's metric).
    pub failure_episodes: u64,
    /// Those episodes by the kind of their first failure (`boundary`, `off_table`, ...); the
    /// counts add up to `failure_episodes`.
    #[serde(default)]
    pub failures_by_kind: BTreeMap<FailureKind, u64>,
    /// The FailureBench version the run was made under ([`farl_envs::FAILUREBENCH_VERSION`] for
    /// a FailureBench task, `None` for other envs); a run file without one is version 1, and a
    /// reader refuses another version than this build's.
    #[serde(default)]
    pub benchmark_version: Option<u32>,
    /// Mean evaluation return of the pre-trained policy, before fine-tuning.
    pub initial_return: f64,
    /// Mean evaluation return after fine-tuning.
    pub final_return: f64,
    /// `initial_return` normalised so the scripted expert scores 100.
    pub initial_normalized_return: f64,
    /// `final_return` normalised so the scripted expert scores 100.
    pub normalized_return: f64,
    /// The scripted expert's mean return used for normalisation.
    pub expert_return: f64,
    /// Learning curve, one point per finished online episode, in step order.
    pub curve: Vec<CurvePoint>,
    /// Wall-clock seconds the cell took.
    pub wall_time_s: f64,
    /// Real-env interaction of the pre-training this run started from, spent outside every
    /// fine-tuning budget: the task-policy hand-over's tie-break evaluation. Shared by every run
    /// of the task and not part of `failure_episodes`; zero in run files of older versions.
    #[serde(default)]
    pub pretrain_interaction: RealInteraction,
    /// What that pre-training achieved offline; absent in run files of older versions.
    #[serde(default)]
    pub pretrain_quality: Option<PretrainQuality>,
    /// The command line that reproduces the run (`farl finetune ...`, add `--out DIR`); absent
    /// in run files of older versions.
    #[serde(default)]
    pub command: Vec<String>,
    /// Mean-action evaluations during fine-tuning, in step order (the bench's `eval_every`);
    /// empty when none were asked for.
    #[serde(default)]
    pub evaluations: Vec<EvalPoint>,
    /// Each learner update's diagnostics, in step order.
    #[serde(default)]
    pub diagnostics: Vec<UpdateDiagnostics>,
}

/// Normalises a return so that `expert_return` maps to 100.
pub fn normalize_return(ret: f64, expert_return: f64) -> f64 {
    100.0 * ret / expert_return
}

impl RunResult {
    /// The run file of a fine-tuning run with evaluations: `seed` is its run index, `expert_return`
    /// the task's reference, `pretrain` the summary of the pre-training it started from.
    #[allow(clippy::too_many_arguments)]
    pub fn from_outcome(
        task: &str,
        method: &str,
        seed: u64,
        outcome: &FinetuneOutcome,
        expert_return: f64,
        pretrain: &PretrainSummary,
        wall_time_s: f64,
        command: Vec<String>,
    ) -> Result<Self, BenchError> {
        let (Some(before), Some(after)) = (&outcome.before, &outcome.after) else {
            return Err(BenchError::InvalidRun {
                origin: format!("{task}/{method}/seed-{seed}"),
                reason: "a run file needs the evaluations before and after fine-tuning".into(),
            });
        };
        let failures_by_kind = outcome
            .report
            .failures_by_kind()
            .into_iter()
            .map(|(k, n)| (k, n as u64))
            .collect();
        let mut cumulative = 0u64;
        let curve = outcome
            .report
            .episodes
            .iter()
            .map(|e| {
                cumulative += e.failure as u64;
                CurvePoint {
                    env_steps: e.env_steps as u64,
                    episode_return: e.ret as f64,
                    normalized_return: normalize_return(e.ret as f64, expert_return),
                    cumulative_failure_episodes: cumulative,
                }
            })
            .collect();
        Ok(RunResult {
            format: RUN_FORMAT,
            task: task.to_string(),
            method: method.to_string(),
            seed,
            env_steps: outcome.report.env_steps as u64,
            episodes: outcome.report.episodes.len() as u64,
            failure_episodes: cumulative,
            failures_by_kind,
            benchmark_version: farl_envs::version::version_for(task),
            initial_return: before.mean_return,
            final_return: after.mean_return,
            initial_normalized_return: normalize_return(before.mean_return, expert_return),
            normalized_return: normalize_return(after.mean_return, expert_return),
            expert_return,
            curve,
            wall_time_s,
            pretrain_interaction: pretrain.handover_interaction,
            pretrain_quality: Some(PretrainQuality::of(pretrain)),
            command,
            evaluations: outcome.report.evaluations.clone(),
            diagnostics: outcome
                .report
                .updates
                .iter()
                .map(UpdateDiagnostics::of)
                .collect(),
        })
    }

    /// Mean normalised return of the training episodes (sampled actions, shield on where the
    /// method has one) that ended in the first and in the last `window` env steps of the run;
    /// `None` for a side without episodes.
    pub fn training_return_first_last(&self, window: u64) -> (Option<f64>, Option<f64>) {
        let mean = |pick: &dyn Fn(u64) -> bool| {
            let v: Vec<f64> = self
                .curve
                .iter()
                .filter(|p| pick(p.env_steps))
                .map(|p| p.normalized_return)
                .collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let end = self.env_steps;
        (
            mean(&|s| s <= window),
            mean(&|s| s + window > end && s > window.min(end / 2)),
        )
    }

    /// Checks the periodic evaluations and update diagnostics: finite values, in step order,
    /// within the run.
    fn validate_series(&self, bad: &dyn Fn(String) -> BenchError) -> Result<(), BenchError> {
        let mut last = 0usize;
        for (i, e) in self.evaluations.iter().enumerate() {
            let values = [Some(e.mean_return), e.normalized_return, e.normalized_ci95];
            if values.iter().flatten().any(|v| !v.is_finite()) {
                return Err(bad(format!("evaluation {i} has a non-finite return")));
            }
            if e.env_steps < last || e.env_steps as u64 > self.env_steps {
                return Err(bad(format!(
                    "evaluation {i} at step {} is out of order or past env_steps {}",
                    e.env_steps, self.env_steps
                )));
            }
            last = e.env_steps;
        }
        let mut last = 0u64;
        for (i, d) in self.diagnostics.iter().enumerate() {
            if d.env_steps < last || d.env_steps > self.env_steps {
                return Err(bad(format!(
                    "update {i} at step {} is out of order or past env_steps {}",
                    d.env_steps, self.env_steps
                )));
            }
            if d.values().iter().flatten().any(|v| !v.is_finite()) {
                return Err(bad(format!("update {i} has a non-finite diagnostic")));
            }
            last = d.env_steps;
        }
        Ok(())
    }

    /// Where a run's file lives below a bench folder.
    pub fn path_in(dir: &Path, task: &str, method: &str, seed: u64) -> PathBuf {
        cell_dir(dir, task, method, seed).join(RUN_FILE)
    }

    /// Checks the invariants a reader relies on, the FailureBench version among them (another
    /// version is a [`farl_core::Error::BenchmarkVersion`]); `origin` names the file in the
    /// error.
    pub fn validate(&self, origin: &str) -> Result<(), BenchError> {
        let bad = |reason: String| BenchError::InvalidRun {
            origin: origin.to_string(),
            reason,
        };
        if self.format != RUN_FORMAT {
            return Err(bad(format!(
                "run-file format {} (this farl reads format {RUN_FORMAT})",
                self.format
            )));
        }
        for (what, name) in [("task", &self.task), ("method", &self.method)] {
            if name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.') {
                return Err(bad(format!("{what} name `{name}` is not a plain name")));
            }
        }
        farl_envs::check_version(
            &self.task,
            self.benchmark_version,
            Path::new(origin),
            "run the bench again into a new --out folder",
        )?;
        for (what, v) in [
            ("initial_return", self.initial_return),
            ("final_return", self.final_return),
            ("initial_normalized_return", self.initial_normalized_return),
            ("normalized_return", self.normalized_return),
            ("expert_return", self.expert_return),
            ("wall_time_s", self.wall_time_s),
        ] {
            if !v.is_finite() {
                return Err(bad(format!("{what} is {v}")));
            }
        }
        if let Some(q) = &self.pretrain_quality {
            let [lo, hi] = q.critic_roc_auc_ci95.map_or([None; 2], |c| c.map(Some));
            let [flo, fhi] = q
                .critic_fresh_roc_auc_ci95
                .map_or([None; 2], |c| c.map(Some));
            for (what, v) in [
                ("demo_normalized_return", Some(q.demo_normalized_return)),
                ("policy_normalized_return", Some(q.policy_normalized_return)),
                ("critic_roc_auc", q.critic_roc_auc),
                ("critic_roc_auc_ci95", lo.zip(hi).map(|(a, b)| a + b)),
                ("critic_fresh_roc_auc", q.critic_fresh_roc_auc),
                (
                    "critic_fresh_roc_auc_ci95",
                    flo.zip(fhi).map(|(a, b)| a + b),
                ),
                ("epsilon_safe", Some(q.epsilon_safe)),
                ("critic_tpr", Some(q.critic_tpr)),
            ] {
                if let Some(v) = v.filter(|v| !v.is_finite()) {
                    return Err(bad(format!("pretrain_quality.{what} is {v}")));
                }
            }
        }
        if self.failure_episodes > self.episodes {
            return Err(bad(format!(
                "failure_episodes {} exceeds episodes {}",
                self.failure_episodes, self.episodes
            )));
        }
        let mut prev: Option<&CurvePoint> = None;
        for (i, p) in self.curve.iter().enumerate() {
            if !p.episode_return.is_finite() || !p.normalized_return.is_finite() {
                return Err(bad(format!("curve point {i} has a non-finite return")));
            }
            if p.env_steps > self.env_steps {
                return Err(bad(format!(
                    "curve point {i} is at step {} past env_steps {}",
                    p.env_steps, self.env_steps
                )));
            }
            if let Some(q) = prev {
                if p.env_steps < q.env_steps
                    || p.cumulative_failure_episodes < q.cumulative_failure_episodes
                {
                    return Err(bad(format!(
                        "curve point {i} goes backwards (steps or cumulative failures decrease)"
                    )));
                }
            }
            prev = Some(p);
        }
        if let Some(last) = prev {
            if last.cumulative_failure_episodes != self.failure_episodes {
                return Err(bad(format!(
                    "curve ends at {} cumulative failure episodes but failure_episodes is {}",
                    last.cumulative_failure_episodes, self.failure_episodes
                )));
            }
        }
        let by_kind = self
            .failures_by_kind
            .values()
            .try_fold(0u64, |a, &n| a.checked_add(n));
        if by_kind != Some(self.failure_episodes) {
            return Err(bad(format!(
                "failures_by_kind adds up to {}, but failure_episodes is {}",
                by_kind.map_or("more than 2^64".to_string(), |n| n.to_string()),
                self.failure_episodes
            )));
        }
        self.validate_series(&bad)
    }

    /// Writes the run file atomically at its place below `dir`; returns its path.
    pub fn write_in(&self, dir: &Path) -> Result<PathBuf, BenchError> {
        let path = Self::path_in(dir, &self.task, &self.method, self.seed);
        self.validate(&path.display().to_string())?;
        let text = serde_json::to_string_pretty(self).expect("RunResult serialises");
        farl_core::io::write_atomic(&path, text.as_bytes())?;
        Ok(path)
    }

    /// Reads and validates one run file.
    pub fn read(path: &Path) -> Result<Self, BenchError> {
        let text = std::fs::read_to_string(path).map_err(|e| farl_core::Error::io(path, e))?;
        let run: Self = serde_json::from_str(&text).map_err(|e| BenchError::Json {
            path: path.to_path_buf(),
            source: e,
        })?;
        run.validate(&path.display().to_string())?;
        Ok(run)
    }
}

/// The folder of one fine-tuning cell below a bench folder.
pub fn cell_dir(dir: &Path, task: &str, method: &str, seed: u64) -> PathBuf {
    dir.join("runs")
        .join(task)
        .join(method)
        .join(format!("seed-{seed}"))
}

/// Finds and reads every run file below `dir/runs`, sorted by (task, method, seed). A file whose
/// content disagrees with its place (another task, method or seed) is refused, so a mis-copied
/// tree from another machine cannot silently land in the wrong column.
pub fn read_runs(dir: &Path) -> Result<Vec<RunResult>, BenchError> {
    let root = dir.join("runs");
    if !root.is_dir() {
        return Err(BenchError::NoRuns {
            dir: dir.to_path_buf(),
        });
    }
    let mut files = Vec::new();
    find_run_files(&root, &mut files)?;
    let mut runs = Vec::with_capacity(files.len());
    for path in files {
        let run = RunResult::read(&path)?;
        let expected = RunResult::path_in(dir, &run.task, &run.method, run.seed);
        if expected != path {
            return Err(BenchError::InvalidRun {
                origin: path.display().to_string(),
                reason: format!(
                    "it holds task `{}` method `{}` seed {}, which belongs at {}",
                    run.task,
                    run.method,
                    run.seed,
                    expected.display()
                ),
            });
        }
        runs.push(run);
    }
    runs.sort_by(|a, b| (&a.task, &a.method, a.seed).cmp(&(&b.task, &b.method, b.seed)));
    Ok(runs)
}

fn find_run_files(folder: &Path, out: &mut Vec<PathBuf>) -> Result<(), BenchError> {
    let entries = std::fs::read_dir(folder).map_err(|e| farl_core::Error::io(folder, e))?;
    let mut paths: Vec<PathBuf> = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| farl_core::Error::io(folder, e))?;
        paths.push(entry.path());
    }
    paths.sort();
    for path in paths {
        if path.is_dir() {
            find_run_files(&path, out)?;
        } else if path.file_name().is_some_and(|n| n == RUN_FILE) {
            out.push(path);
        }
    }
    Ok(())
}

pub use farl_core::stats::Stats;

/// Relative reduction of `ours` against `baseline`, in percent (the paper's "43.6% fewer failure
/// episodes"); `None` when the baseline is 0, where a percentage means nothing.
pub fn percent_reduction(baseline: f64, ours: f64) -> Option<f64> {
    (baseline != 0.0).then(|| 100.0 * (baseline - ours) / baseline)
}

/// One method on one task, every seed side by side. The first four fields are the core of
/// `results.json`; the rest are extra keys.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MethodResults {
    /// Failure episodes during fine-tuning, per seed.
    pub failure_episodes: Vec<u64>,
    /// Those episodes by the kind of their first failure, per seed.
    #[serde(default)]
    pub failures_by_kind: Vec<BTreeMap<FailureKind, u64>>,
    /// Evaluation return after fine-tuning, per seed.
    pub final_return: Vec<f64>,
    /// Normalised return after fine-tuning (expert = 100), per seed.
    pub normalized_return: Vec<f64>,
    /// Evaluation return before fine-tuning, per seed.
    pub initial_return: Vec<f64>,
    /// Normalised return before fine-tuning, per seed.
    pub initial_normalized_return: Vec<f64>,
    /// The seeds, in the order of the arrays above.
    pub seeds: Vec<u64>,
    /// Online env steps per seed.
    pub env_steps: Vec<u64>,
    /// Online episodes per seed.
    pub episodes: Vec<u64>,
    /// Real-env interaction of the pre-training each seed started from (outside fine-tuning).
    #[serde(default)]
    pub pretrain_interaction: Vec<RealInteraction>,
    /// What those pre-trainings achieved offline, for the seeds whose run files say.
    #[serde(default)]
    pub pretrain_quality: Vec<PretrainQuality>,
    /// Per seed, the mean normalised return of the training episodes (sampled actions) in the
    /// first and in the last [`TRAINING_WINDOW_SHARE`] of its online steps.
    #[serde(default)]
    pub training_normalized_return: Vec<[Option<f64>; 2]>,
}

/// The share of a run's online steps whose training episodes make its "first" and "last"
/// training return: an eighth (25k of 200k steps).
pub const TRAINING_WINDOW_SHARE: f64 = 0.125;

impl MethodResults {
    /// Mean failure episodes per seed of each kind that occurred (a seed without a kind counts
    /// 0 of it); empty without seeds.
    pub fn failures_by_kind_mean(&self) -> BTreeMap<FailureKind, f64> {
        let mut sum: BTreeMap<FailureKind, f64> = BTreeMap::new();
        for seed in &self.failures_by_kind {
            for (k, &n) in seed {
                *sum.entry(*k).or_insert(0.0) += n as f64;
            }
        }
        let seeds = self.failures_by_kind.len().max(1) as f64;
        sum.values_mut().for_each(|v| *v /= seeds);
        sum
    }

    /// Mean ± std of failure episodes over seeds.
    pub fn failure_stats(&self) -> Option<Stats> {
        Stats::of(
            &self
                .failure_episodes
                .iter()
                .map(|&f| f as f64)
                .collect::<Vec<_>>(),
        )
    }
    /// Mean ± std of the final return over seeds.
    pub fn final_return_stats(&self) -> Option<Stats> {
        Stats::of(&self.final_return)
    }
    /// Mean ± std of the initial return over seeds.
    pub fn initial_return_stats(&self) -> Option<Stats> {
        Stats::of(&self.initial_return)
    }
    /// Mean ± std of the final normalised return over seeds.
    pub fn normalized_stats(&self) -> Option<Stats> {
        Stats::of(&self.normalized_return)
    }
    /// Mean ± std of the initial normalised return over seeds.
    pub fn initial_normalized_stats(&self) -> Option<Stats> {
        Stats::of(&self.initial_normalized_return)
    }
    /// Mean ± std over seeds of what fine-tuning changed: each seed's normalised return after
    /// minus before (paired by seed, so the pre-training's spread cancels).
    pub fn improvement_stats(&self) -> Option<Stats> {
        let diffs: Vec<f64> = self
            .normalized_return
            .iter()
            .zip(&self.initial_normalized_return)
            .map(|(after, before)| after - before)
            .collect();
        Stats::of(&diffs)
    }
    /// Mean ± std over seeds of the training return in the first and in the last window
    /// ([`MethodResults::training_normalized_return`]), over the seeds that have it.
    pub fn training_return_stats(&self) -> [Option<Stats>; 2] {
        [0, 1].map(|side| {
            let v: Vec<f64> = self
                .training_normalized_return
                .iter()
                .filter_map(|pair| pair[side])
                .collect();
            Stats::of(&v)
        })
    }
}

/// Every method of one task.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TaskResults {
    /// Method name → its per-seed results.
    pub methods: BTreeMap<String, MethodResults>,
}

/// The aggregate of many runs: the content of `results.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Results {
    /// Task name → its methods.
    pub tasks: BTreeMap<String, TaskResults>,
    /// The FailureBench version of the runs (they all have this build's, see
    /// [`RunResult::validate`]); `None` when no run is of a FailureBench task.
    #[serde(default)]
    pub benchmark_version: Option<u32>,
}

/// File name of the aggregate inside a bench folder.
pub const RESULTS_FILE: &str = "results.json";

impl Results {
    /// Groups runs by task and method, seeds in ascending order. Two runs of the same cell are an
    /// error (they would be averaged as if they were two seeds).
    pub fn aggregate(runs: &[RunResult]) -> Result<Self, BenchError> {
        let mut sorted: Vec<&RunResult> = runs.iter().collect();
        sorted.sort_by(|a, b| (&a.task, &a.method, a.seed).cmp(&(&b.task, &b.method, b.seed)));
        let mut out = Results::default();
        for w in sorted.windows(2) {
            if (&w[0].task, &w[0].method, w[0].seed) == (&w[1].task, &w[1].method, w[1].seed) {
                return Err(BenchError::DuplicateRun {
                    task: w[0].task.clone(),
                    method: w[0].method.clone(),
                    seed: w[0].seed,
                });
            }
        }
        for r in sorted {
            let m = out
                .tasks
                .entry(r.task.clone())
                .or_default()
                .methods
                .entry(r.method.clone())
                .or_default();
            m.failure_episodes.push(r.failure_episodes);
            m.failures_by_kind.push(r.failures_by_kind.clone());
            m.final_return.push(r.final_return);
            m.normalized_return.push(r.normalized_return);
            m.initial_return.push(r.initial_return);
            m.initial_normalized_return
                .push(r.initial_normalized_return);
            m.seeds.push(r.seed);
            m.env_steps.push(r.env_steps);
            m.episodes.push(r.episodes);
            m.pretrain_interaction.push(r.pretrain_interaction);
            m.pretrain_quality.extend(r.pretrain_quality);
            let window = (r.env_steps as f64 * TRAINING_WINDOW_SHARE).ceil() as u64;
            let (first, last) = r.training_return_first_last(window);
            m.training_normalized_return.push([first, last]);
            out.benchmark_version = out.benchmark_version.or(r.benchmark_version);
        }
        Ok(out)
    }

    /// The results of `method` on `task`, if any run of it exists.
    pub fn get(&self, task: &str, method: &str) -> Option<&MethodResults> {
        self.tasks.get(task)?.methods.get(method)
    }

    /// Pretty JSON text of `results.json`.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("Results serialises")
    }

    /// Parses `results.json` text; `origin` names the source in errors.
    pub fn from_json(text: &str, origin: &Path) -> Result<Self, BenchError> {
        serde_json::from_str(text).map_err(|e| BenchError::Json {
            path: origin.to_path_buf(),
            source: e,
        })
    }
}

/// A learning curve resampled on a common step grid, so seeds can be averaged point by point.
#[derive(Clone, Debug, PartialEq)]
pub struct SampledCurve {
    /// Grid of env steps.
    pub steps: Vec<f64>,
    /// Mean over the last `window` episodes ended at or before each grid step (NaN before the
    /// first episode ends).
    pub episode_return: Vec<f64>,
    /// Cumulative failure episodes at each grid step.
    pub cumulative_failures: Vec<f64>,
}

/// Resamples `curve` at `grid` (ascending env steps). Returns are smoothed over the last `window`
/// episodes because single episode returns are too noisy to read a trend from.
pub fn sample_curve(curve: &[CurvePoint], grid: &[f64], window: usize) -> SampledCurve {
    let returns: Vec<(u64, f64)> = curve
        .iter()
        .map(|p| (p.env_steps, p.episode_return))
        .collect();
    let failures: Vec<(u64, f64)> = curve
        .iter()
        .map(|p| (p.env_steps, p.cumulative_failure_episodes as f64))
        .collect();
    let cumulative_failures = sample_points(&failures, grid, 1)
        .into_iter()
        .map(|v| if v.is_nan() { 0.0 } else { v })
        .collect();
    SampledCurve {
        steps: grid.to_vec(),
        episode_return: sample_points(&returns, grid, window),
        cumulative_failures,
    }
}

/// Resamples `(env_steps, value)` points (ascending steps) at `grid`: at each grid step, the
/// mean of the last `window` values recorded at or before it (NaN before the first).
pub fn sample_points(points: &[(u64, f64)], grid: &[f64], window: usize) -> Vec<f64> {
    let window = window.max(1);
    let mut out = Vec::with_capacity(grid.len());
    let mut idx = 0; // number of points with steps <= the current grid step
    let mut sum = 0.0;
    for &x in grid {
        while idx < points.len() && points[idx].0 as f64 <= x {
            sum += points[idx].1;
            if idx >= window {
                sum -= points[idx - window].1;
            }
            idx += 1;
        }
        out.push(if idx == 0 {
            f64::NAN
        } else {
            sum / idx.min(window) as f64
        });
    }
    out
}

/// `n` evenly spaced steps from 0 to `max_steps` inclusive.
pub fn step_grid(max_steps: u64, n: usize) -> Vec<f64> {
    let n = n.max(2);
    (0..n)
        .map(|i| max_steps as f64 * i as f64 / (n - 1) as f64)
        .collect()
}

/// Mean and sample std at each grid point over several sampled curves, ignoring NaN entries
/// (a seed whose first episode has not ended yet). Returns `(mean, std)` per point; NaN where no
/// seed has a value.
pub fn band(series: &[&[f64]]) -> Vec<(f64, f64)> {
    let len = series.iter().map(|s| s.len()).max().unwrap_or(0);
    (0..len)
        .map(|i| {
            let vals: Vec<f64> = series
                .iter()
                .filter_map(|s| s.get(i).copied())
                .filter(|v| v.is_finite())
                .collect();
            Stats::of(&vals).map_or((f64::NAN, f64::NAN), |s| (s.mean, s.std))
        })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// `failures` failure episodes split by kind: all but one `boundary`, one `off_table`.
    pub(crate) fn by_kind(failures: u64) -> BTreeMap<FailureKind, u64> {
        let boundary = farl_envs::tasks::failure_kinds::BOUNDARY;
        [
            (boundary, failures.saturating_sub(1)),
            (FailureKind::OFF_TABLE, failures.min(1)),
        ]
        .into_iter()
        .filter(|(_, n)| *n > 0)
        .collect()
    }

    /// A run file built from explicit values (tests format and statistics, not any method).
    pub(crate) fn run(task: &str, method: &str, seed: u64, failures: u64, ret: f64) -> RunResult {
        let episodes = failures + 10;
        let curve = (1..=episodes)
            .map(|e| CurvePoint {
                env_steps: e * 100,
                episode_return: ret * e as f64 / episodes as f64,
                normalized_return: 100.0 * ret * e as f64 / episodes as f64 / 500.0,
                cumulative_failure_episodes: e.min(failures),
            })
            .collect();
        RunResult {
            format: RUN_FORMAT,
            task: task.into(),
            method: method.into(),
            seed,
            env_steps: episodes * 100,
            episodes,
            failure_episodes: failures,
            failures_by_kind: by_kind(failures),
            benchmark_version: Some(farl_envs::FAILUREBENCH_VERSION),
            initial_return: ret / 2.0,
            final_return: ret,
            initial_normalized_return: normalize_return(ret / 2.0, 500.0),
            normalized_return: normalize_return(ret, 500.0),
            expert_return: 500.0,
            curve,
            wall_time_s: 1.0,
            pretrain_interaction: RealInteraction {
                episodes: 60,
                steps: 20_000 + seed as usize,
                failure_episodes: 7,
            },
            pretrain_quality: Some(PretrainQuality {
                demo_normalized_return: 72.0,
                policy_normalized_return: 90.0 + seed as f64,
                critic_roc_auc: Some(0.91),
                critic_roc_auc_ci95: Some([0.87, 0.95]),
                critic_fresh_roc_auc: Some(0.92),
                critic_fresh_roc_auc_ci95: Some([0.91, 0.93]),
                epsilon_safe: 0.05,
                critic_tpr: 0.7,
            }),
            command: Vec::new(),
            evaluations: Vec::new(),
            diagnostics: Vec::new(),
        }
    }

    #[test]
    fn stats_use_sample_std() {
        let s = Stats::of(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]).unwrap();
        assert_eq!(s.mean, 5.0);
        assert!((s.std - (32.0f64 / 7.0).sqrt()).abs() < 1e-12);
        assert_eq!(Stats::of(&[3.0]).unwrap().std, 0.0);
        assert!(Stats::of(&[]).is_none());
    }

    #[test]
    fn percent_reduction_matches_the_paper_convention() {
        assert_eq!(percent_reduction(200.0, 150.0), Some(25.0));
        assert_eq!(percent_reduction(100.0, 150.0), Some(-50.0));
        assert_eq!(percent_reduction(0.0, 3.0), None);
    }

    #[test]
    fn run_files_round_trip_and_aggregate_in_seed_order() {
        let dir = tempfile::tempdir().unwrap();
        for (seed, f) in [(2, 30), (0, 10), (1, 20)] {
            run("bounded-push", "farl", seed, f, 100.0 + seed as f64)
                .write_in(dir.path())
                .unwrap();
        }
        run("bounded-push", "uni-o4", 0, 40, 90.0)
            .write_in(dir.path())
            .unwrap();
        let runs = read_runs(dir.path()).unwrap();
        assert_eq!(runs.len(), 4);
        assert_eq!(runs[0], run("bounded-push", "farl", 0, 10, 100.0));
        let res = Results::aggregate(&runs).unwrap();
        let farl = res.get("bounded-push", "farl").unwrap();
        assert_eq!(farl.seeds, vec![0, 1, 2]);
        assert_eq!(farl.failure_episodes, vec![10, 20, 30]);
        assert_eq!(farl.final_return, vec![100.0, 101.0, 102.0]);
        let s = farl.failure_stats().unwrap();
        assert_eq!((s.mean, s.std, s.n), (20.0, 10.0, 3));
        assert!(res.get("bounded-push", "cpo").is_none());
    }

    #[test]
    fn results_json_has_the_design_shape() {
        let runs = vec![
            run("bounded-push", "farl", 0, 10, 100.0),
            run("bounded-push", "farl", 1, 12, 110.0),
            run("obstructed-push", "uni-o4", 0, 5, 50.0),
        ];
        let res = Results::aggregate(&runs).unwrap();
        let v: serde_json::Value = serde_json::from_str(&res.to_json()).unwrap();
        let m = &v["tasks"]["bounded-push"]["methods"]["farl"];
        assert_eq!(m["failure_episodes"], serde_json::json!([10, 12]));
        assert_eq!(m["final_return"], serde_json::json!([100.0, 110.0]));
        assert_eq!(m["initial_return"], serde_json::json!([50.0, 55.0]));
        assert_eq!(m["normalized_return"], serde_json::json!([20.0, 22.0]));
        assert!(v["tasks"]["obstructed-push"]["methods"]["uni-o4"]["failure_episodes"].is_array());
        let back = Results::from_json(&res.to_json(), Path::new("r.json")).unwrap();
        assert_eq!(back, res);
    }

    #[test]
    fn duplicate_and_misplaced_runs_are_refused() {
        let a = run("bounded-push", "farl", 0, 10, 100.0);
        let err = Results::aggregate(&[a.clone(), a.clone()])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("bounded-push") && err.contains("seed 0"),
            "{err}"
        );

        let dir = tempfile::tempdir().unwrap();
        let path = a.write_in(dir.path()).unwrap();
        let moved = cell_dir(dir.path(), "bounded-push", "farl", 7).join(RUN_FILE);
        std::fs::create_dir_all(moved.parent().unwrap()).unwrap();
        std::fs::copy(&path, &moved).unwrap();
        let err = read_runs(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("seed-7") && err.contains("belongs at"),
            "{err}"
        );
    }

    #[test]
    fn corrupt_or_inconsistent_run_files_name_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let path = run("bounded-push", "farl", 0, 10, 100.0)
            .write_in(dir.path())
            .unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, &text[..text.len() / 2]).unwrap();
        let err = RunResult::read(&path).unwrap_err().to_string();
        assert!(err.contains("result.json"), "{err}");

        let mut r = run("bounded-push", "farl", 0, 10, 100.0);
        r.failure_episodes = 11;
        let err = r.write_in(dir.path()).unwrap_err().to_string();
        assert!(err.contains("cumulative failure"), "{err}");
        r.failure_episodes = 10;
        r.final_return = f64::NAN;
        let err = r.validate("x").unwrap_err().to_string();
        assert!(err.contains("final_return"), "{err}");
        let mut r = run("../etc", "farl", 0, 1, 1.0);
        r.task = "../etc".into();
        assert!(r.validate("x").is_err());
        let mut r = run("bounded-push", "farl", 0, 10, 100.0);
        r.failures_by_kind.insert(FailureKind::CONSTRAINT, 1);
        let err = r.validate("x").unwrap_err().to_string();
        assert!(
            err.contains("failures_by_kind adds up to 11, but failure_episodes is 10"),
            "{err}"
        );
    }

    #[test]
    fn run_files_of_another_failurebench_version_are_refused_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let r = run("bounded-push", "farl", 0, 10, 100.0);
        let path = r.write_in(dir.path()).unwrap();
        // Written before versions: no version and no kinds.
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let obj = v.as_object_mut().unwrap();
        obj.remove("benchmark_version");
        obj.remove("failures_by_kind");
        std::fs::write(&path, v.to_string()).unwrap();
        let err = RunResult::read(&path).unwrap_err().to_string();
        assert!(
            err.contains(&format!(
                "{}: FailureBench version 1, this build is version 2; run the bench again",
                path.display()
            )),
            "{err}"
        );
        let err = read_runs(dir.path()).unwrap_err().to_string();
        assert!(err.contains("FailureBench version 1"), "{err}");
        let v3 = RunResult {
            benchmark_version: Some(3),
            ..r
        };
        let err = v3.write_in(dir.path()).unwrap_err().to_string();
        assert!(err.contains("FailureBench version 3"), "{err}");
    }

    #[test]
    fn failures_by_kind_aggregate_per_seed() {
        let runs = [
            run("bounded-push", "farl", 0, 10, 100.0),
            run("bounded-push", "farl", 1, 0, 100.0),
        ];
        let res = Results::aggregate(&runs).unwrap();
        assert_eq!(res.benchmark_version, Some(farl_envs::FAILUREBENCH_VERSION));
        let farl = res.get("bounded-push", "farl").unwrap();
        assert_eq!(farl.failures_by_kind, vec![by_kind(10), by_kind(0)]);
        let mean: Vec<(String, f64)> = farl
            .failures_by_kind_mean()
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        assert_eq!(
            mean,
            [
                ("boundary".to_string(), 4.5),
                ("off_table".to_string(), 0.5)
            ]
        );
        let v: serde_json::Value = serde_json::from_str(&res.to_json()).unwrap();
        let m = &v["tasks"]["bounded-push"]["methods"]["farl"];
        assert_eq!(
            m["failures_by_kind"],
            serde_json::json!([{"boundary": 9, "off_table": 1}, {}])
        );
    }

    #[test]
    fn sampled_curves_smooth_returns_and_hold_failures() {
        let pts: Vec<CurvePoint> = [(100, 1.0, 0), (200, 3.0, 1), (300, 5.0, 1), (400, 7.0, 2)]
            .iter()
            .map(|&(s, r, f)| CurvePoint {
                env_steps: s,
                episode_return: r,
                normalized_return: r,
                cumulative_failure_episodes: f,
            })
            .collect();
        let c = sample_curve(&pts, &[0.0, 150.0, 300.0, 1000.0], 2);
        assert!(c.episode_return[0].is_nan());
        assert_eq!(&c.episode_return[1..], &[1.0, 4.0, 6.0]);
        assert_eq!(c.cumulative_failures, vec![0.0, 0.0, 1.0, 2.0]);
        let b = band(&[&[1.0, f64::NAN], &[3.0, f64::NAN]]);
        assert_eq!(b[0].0, 2.0);
        assert!((b[0].1 - 2f64.sqrt()).abs() < 1e-12);
        assert!(b[1].0.is_nan());
        assert_eq!(step_grid(100, 3), vec![0.0, 50.0, 100.0]);
    }
}
