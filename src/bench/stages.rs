//! The real stage table of `farl bench` on FailureBench: what each stage of the pipeline does, by
//! calling farl-envs (scripted policies, rollouts) and farl-algos (fine-tuning). The orchestration
//! lives in [`super::pipeline`]; this file only composes the crates' public functions.
//!
//! Stages per task, in order:
//! - `demos`: task and recovery demonstrations (farl-envs' noisy expert and scripted recovery);
//! - `pretrain`: farl-algos' offline phase on them (Uni-O4 task and recovery policies, failure
//!   demos from the pre-trained policy, world model, ε_safe calibration), artifacts and its
//!   `summary.json` in the stage folder;
//! - then, per method × seed, a cell: [`run_cell`], exactly what `farl finetune` runs (the
//!   method's experiment built from the pre-trained artifacts, the task policy evaluated,
//!   fine-tuned online with metrics written to the cell folder, and evaluated again); the run
//!   file records the `farl finetune` command that reproduces it.
//!
//! Returns are normalised by farl-envs' expert reference (`farl_envs::reference`), so every crate
//! reports the same normalised numbers.

use std::path::Path;
use std::time::Instant;

use farl_algos::finetune::{
    finetune, FinetuneOutcome, FinetuneRequest, PeriodicEvalRequest, SessionMode,
};
use farl_algos::methods::{find_method, METHODS as ALGO_METHODS};
use farl_algos::pretrain::{pretrain, PretrainSummary, PRETRAIN_SUMMARY};
use farl_algos::runner::RunReport;
use farl_core::rng::Stream;
use farl_core::ExperimentConfig;
use farl_envs::demos::{self, DemoConfig};
use farl_envs::reference;
use farl_envs::Task;
use serde::{Deserialize, Serialize};

use super::pipeline::{CellCtx, Progress, StageError, Stages, TaskCtx};
use super::results::RunResult;
use super::ProfileSettings;

/// Stage collecting the task and recovery demonstrations into its folder, as `task.mcap` and
/// `recovery.mcap`: the data folder the offline phase reads.
pub const DEMOS_STAGE: &str = "demos";
/// Summary of the demos stage inside its folder.
pub const DEMOS_SUMMARY: &str = "demos.json";
/// Stage running farl-algos' offline phase on the demos (failure demos from the pre-trained
/// policy are collected there); the cells load its artifacts (`farl_algos::artifacts`).
pub const PRETRAINED_STAGE: &str = "pretrain";

/// What the demos stage collected.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemosSummary {
    /// Task.
    pub task: String,
    /// Task-demo episodes and transitions.
    pub task_episodes: usize,
    /// Transitions of the task demos.
    pub task_transitions: usize,
    /// Mean normalised return of the task demos (the medium policy's level).
    pub task_normalized_return: f64,
    /// Recovery-demo transitions.
    pub recovery_transitions: usize,
    /// Near-failure starts the scripted recovery led away from failure.
    pub recoveries_avoided: usize,
    /// Near-failure starts tried.
    pub recovery_starts: usize,
}

/// Collects a task's task and recovery demonstrations into `dir` (`task.mcap`, `recovery.mcap`,
/// `demos.json`).
pub fn collect_demos(
    task: &str,
    settings: &ProfileSettings,
    dir: &std::path::Path,
) -> farl_core::Result<DemosSummary> {
    let t = Task::from_name(task)?;
    let cfg = DemoConfig::for_task(t);
    let seed = Stream::Demos.of(settings.data_seed);
    let task_seed = Stream::TaskDemos.of(seed);
    let task_data = demos::collect_task_demos(t, settings.task_demos, task_seed, &cfg)?;
    task_data.save_mcap(dir.join("task.mcap"))?;
    let rec_seed = Stream::RecoveryDemos.of(seed);
    let (rec_data, rec) =
        demos::collect_recovery_demos(t, settings.recovery_demos, rec_seed, &cfg)?;
    rec_data.save_mcap(dir.join("recovery.mcap"))?;
    let eps = task_data.episodes();
    let summary = DemosSummary {
        task: task.to_string(),
        task_episodes: eps.len(),
        task_transitions: task_data.len(),
        task_normalized_return: reference::mean_normalized_return(t, &task_data),
        recovery_transitions: rec_data.len(),
        recoveries_avoided: rec.avoided,
        recovery_starts: rec.starts,
    };
    let text = serde_json::to_string_pretty(&summary).expect("serialises");
    farl_core::io::write_atomic(dir.join(DEMOS_SUMMARY), text.as_bytes())?;
    Ok(summary)
}

/// What [`run_cell`] produced.
pub struct CellOutcome {
    /// The run.
    pub outcome: FinetuneOutcome,
    /// Its run file, when it was evaluated before and after.
    pub result: Option<RunResult>,
}

/// One fine-tuning run: what `farl finetune` and a bench cell both call. It runs `cfg` from the
/// pre-training in `pretrained` within `budget` (ending early when `stop` says so), writes the run's metrics into `out` (with its
/// run file `result.json` when the run was evaluated) and returns the run file, which records
/// the command that reproduces it.
pub fn run_cell(
    cfg: &ExperimentConfig,
    pretrained: &Path,
    budget: &CellBudget,
    out: Option<&Path>,
    (stop, session): (Option<fn() -> bool>, SessionMode),
    mut on_progress: impl FnMut(usize, &RunReport),
) -> Result<CellOutcome, StageError> {
    let t0 = Instant::now();
    // The pre-training's task first: a mismatch is the error to report, whatever else is wrong.
    farl_algos::artifacts::Manifest::load(pretrained)?.check_task(&cfg.task, pretrained)?;
    // Read before fine-tuning so a malformed summary fails the run at once; without one (a
    // folder written by hand) the run has no run file.
    let summary = match pretrained.join(PRETRAIN_SUMMARY).exists() {
        true => Some(PretrainSummary::load(pretrained)?),
        false => None,
    };
    let envs = cfg.env_plugin()?;
    let req = FinetuneRequest {
        cfg,
        pretrained,
        envs: &envs,
        n_envs: budget.num_envs,
        steps: budget.steps,
        episodes: budget.episodes,
        stop,
        eval_episodes: budget.eval_episodes,
        periodic_eval: budget.periodic_eval,
        session,
    };
    let outcome = finetune(&req, out, &mut on_progress)?;
    let result = match (&outcome.before, &outcome.after, &summary) {
        (Some(_), Some(_), Some(summary)) => Some(RunResult::from_outcome(
            &cfg.task,
            &cfg.method,
            cfg.seed,
            &outcome,
            reference::expert_reference_return(Task::from_name(&cfg.task)?),
            summary,
            t0.elapsed().as_secs_f64(),
            budget.command(cfg, pretrained),
        )?),
        _ => None,
    };
    if let (Some(dir), Some(r)) = (out, &result) {
        let text = serde_json::to_string_pretty(r).expect("RunResult serialises");
        farl_core::io::write_atomic(dir.join(super::results::RUN_FILE), text.as_bytes())?;
    }
    Ok(CellOutcome { outcome, result })
}

/// The budget of one run: online steps, parallel envs, evaluation episodes (`None`: the
/// defaults of `farl_algos::finetune`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CellBudget {
    /// Online env steps.
    pub steps: usize,
    /// Also stop after this many finished episodes (`None`: the steps alone).
    pub episodes: Option<usize>,
    /// Parallel envs.
    pub num_envs: Option<usize>,
    /// Evaluation episodes before and after.
    pub eval_episodes: Option<usize>,
    /// Periodic mean-action evaluations during the run (`None`: none).
    pub periodic_eval: Option<PeriodicEvalRequest>,
}

impl CellBudget {
    /// The `farl finetune` command line of a method's run `cfg` (add `--out DIR`).
    pub fn command(&self, cfg: &ExperimentConfig, pretrained: &Path) -> Vec<String> {
        let mut args: Vec<String> = vec!["farl".into(), "finetune".into()];
        let mut flag = |name: &str, value: String| {
            args.push(format!("--{name}"));
            args.push(value);
        };
        flag("task", cfg.task.clone());
        flag("method", cfg.method.clone());
        flag("pretrained", pretrained.display().to_string());
        flag("steps", self.steps.to_string());
        if let Some(n) = self.episodes {
            flag("episodes", n.to_string());
        }
        if let Some(n) = self.num_envs {
            flag("envs", n.to_string());
        }
        flag("seed", cfg.seed.to_string());
        flag("data-seed", cfg.data_seed.to_string());
        if let Some(n) = self.eval_episodes {
            flag("eval-episodes", n.to_string());
        }
        if let Some(p) = self.periodic_eval {
            flag("eval-every", p.every_steps.to_string());
            flag("eval-every-episodes", p.episodes.to_string());
        }
        args
    }
}

/// The FailureBench stage table (see the module docs for what exists yet).
#[derive(Clone, Copy, Debug, Default)]
pub struct FailureBenchStages;

impl Stages for FailureBenchStages {
    fn prepare_stages(&self) -> Vec<&'static str> {
        vec![DEMOS_STAGE, PRETRAINED_STAGE]
    }

    fn methods(&self) -> Vec<String> {
        ALGO_METHODS.iter().map(|m| m.name.to_string()).collect()
    }

    fn prepare_cost(&self, stage: &str, s: &ProfileSettings) -> u64 {
        match stage {
            // Scripted rollouts at physics speed (~25k steps/s) are cheap next to fine-tuning,
            // which also runs networks: count a demo step as a tenth of an online step.
            DEMOS_STAGE => ((s.task_demos + s.recovery_demos) as u64 * 500) / 10,
            // Measured on 2 cores: the offline phase at farl-algos' default budgets (~9 min on
            // one core, 542 s in `farl run`) takes about as long as this many online PPO steps
            // (~3-4k steps/s).
            PRETRAINED_STAGE => 2_000_000,
            _ => s.steps,
        }
    }

    fn prepare(
        &self,
        stage: &str,
        ctx: &TaskCtx<'_>,
        progress: &Progress,
    ) -> Result<(), StageError> {
        match stage {
            DEMOS_STAGE => {
                let d = collect_demos(ctx.task, ctx.settings, &ctx.stage_dir(DEMOS_STAGE))?;
                progress.message(format!(
                    "{} task, {} recovery transitions; demos at {:.0} normalised",
                    d.task_transitions, d.recovery_transitions, d.task_normalized_return
                ));
                Ok(())
            }
            PRETRAINED_STAGE => {
                let out = ctx.stage_dir(PRETRAINED_STAGE);
                pretrain(
                    ctx.task,
                    &ctx.stage_dir(DEMOS_STAGE),
                    &out,
                    &ctx.settings.pretrain,
                    Stream::Pretrain.of(ctx.settings.data_seed),
                    &mut |m: &str| progress.message(m.to_string()),
                )?;
                Ok(())
            }
            other => Err(format!("unknown preparation stage `{other}`").into()),
        }
    }

    fn finetune(&self, cell: &CellCtx<'_>, progress: &Progress) -> Result<RunResult, StageError> {
        let mut cfg = find_method(cell.method)?.experiment(cell.task, cell.seed);
        cfg.data_seed = cell.settings.data_seed;
        let budget = CellBudget {
            steps: cell.settings.steps as usize,
            episodes: None,
            num_envs: Some(cell.settings.num_envs),
            eval_episodes: Some(cell.settings.eval_episodes),
            periodic_eval: (cell.settings.eval_every > 0).then_some(PeriodicEvalRequest {
                every_steps: cell.settings.eval_every as usize,
                episodes: cell.settings.eval_episodes,
            }),
        };
        let pretrained = cell.prepared.stage_dir(PRETRAINED_STAGE);
        let mut reported = 0usize;
        let run = run_cell(
            &cfg,
            &pretrained,
            &budget,
            Some(&cell.out_dir),
            (None, SessionMode::Off),
            |steps, r| {
                progress.advance((steps - reported) as u64);
                reported = steps;
                progress.message(format!("failure episodes {}", r.failure_episodes()));
            },
        )?;
        run.result.ok_or_else(|| {
            format!("{}/{}: the run was not evaluated", cell.task, cell.method).into()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::pipeline::{run, Only, Plan, Profile};

    #[test]
    fn the_preparation_stages_run_for_real_through_the_pipeline_and_resume() {
        let dir = tempfile::tempdir().unwrap();
        let settings = ProfileSettings::smoke();
        let plan = Plan {
            tasks: vec!["bounded-push".into()],
            methods: vec!["farl".into()],
            seeds: vec![0],
            settings,
            jobs: 1,
            only: Only::Prepare,
        };
        let s = run(dir.path(), &plan, &FailureBenchStages, false).unwrap();
        assert_eq!(s.ran, vec!["bounded-push/demos", "bounded-push/pretrain"]);
        let stage = dir.path().join("work/bounded-push/demos");
        let task = farl_core::Dataset::load_mcap(stage.join("task.mcap")).unwrap();
        assert_eq!(task.episodes().len(), 2);
        let rec = farl_core::Dataset::load_mcap(stage.join("recovery.mcap")).unwrap();
        assert!(!rec.is_empty());
        let summary: DemosSummary =
            serde_json::from_str(&std::fs::read_to_string(stage.join(DEMOS_SUMMARY)).unwrap())
                .unwrap();
        assert_eq!(summary.task_transitions, task.len());
        assert!(summary.task_normalized_return.is_finite());
        let s = run(dir.path(), &plan, &FailureBenchStages, false).unwrap();
        assert!(s.ran.is_empty() && s.skipped.len() == 2, "{s:?}");
    }

    #[test]
    fn unknown_tasks_fail_the_stage_with_the_task_list() {
        let settings = ProfileSettings::preset(Profile::Quick);
        let dir = tempfile::tempdir().unwrap();
        let err = collect_demos("bounded-pull", &settings, dir.path())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("bounded-pull") && err.contains("bounded-push"),
            "{err}"
        );
    }
}
