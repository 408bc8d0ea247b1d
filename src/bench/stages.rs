//! The real stage table of `farl bench` on FailureBench: what each stage of the pipeline does, by
//! calling farl-envs (scripted policies, rollouts) and farl-algos (fine-tuning). The orchestration
//! lives in [`super::pipeline`]; this file only composes the crates' public functions.
//!
//! Stages per task, in order:
//! - `demos`: task and recovery demonstrations (farl-envs' noisy expert and scripted recovery);
//! - `pretrain`: farl-algos' offline phase on them (Uni-O4 task and recovery policies, failure
//!   demos from the pre-trained policy, world model, ε_safe calibration), artifacts and its
//!   `summary.json` in the stage folder;
//! - then, per method × seed, a cell: the method's experiment built from the pre-trained
//!   artifacts (`farl_algos::finetune::build_experiment`), the task policy evaluated, fine-tuned
//!   online (`farl_algos::runner::run_online`, metrics written to the cell folder), and evaluated
//!   again.
//!
//! Returns are normalised by farl-envs' expert reference (`farl_envs::reference`), so every crate
//! reports the same normalised numbers.

use std::time::Instant;

use farl_algos::finetune::{build_experiment, SUMMARY_WINDOW};
use farl_algos::methods::{find_method, METHODS as ALGO_METHODS};
use farl_algos::pretrain::{pretrain, PretrainSummary, RealInteraction};
use farl_algos::runner::{run_online, RunOptions, RunReport};
use farl_core::rng::derive_seed;
use farl_core::{Env, Policy};
use farl_envs::demos::{self, DemoConfig};
use farl_envs::reference;
use farl_envs::rollout::{evaluate, RolloutStats};
use farl_envs::{FailureBench, Task};
use serde::{Deserialize, Serialize};

use super::pipeline::{CellCtx, Progress, StageError, Stages, TaskCtx};
use super::results::{normalize_return, CurvePoint, PretrainQuality, RunResult, RUN_FORMAT};
use super::ProfileSettings;

/// Stage collecting the task and recovery demonstrations (DESIGN §4) into its folder, as
/// `task.mcap` and `recovery.mcap`: the data folder the offline phase reads.
pub const DEMOS_STAGE: &str = "demos";
/// Summary of the demos stage inside its folder.
pub const DEMOS_SUMMARY: &str = "demos.json";
/// Stage running farl-algos' offline phase on the demos (failure demos from the pre-trained
/// policy are collected there); the cells load its artifacts (`farl_algos::artifacts`).
pub const PRETRAINED_STAGE: &str = "pretrain";

/// Streams of [`derive_seed`] so every stochastic part of a cell has its own seed.
const SEED_DEMOS: u64 = 0;
const SEED_PRETRAIN: u64 = 5;
const SEED_EXPERIMENT: u64 = 1;
const SEED_EVAL_BEFORE: u64 = 2;
const SEED_EVAL_AFTER: u64 = 3;
const SEED_ONLINE: u64 = 4;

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
    /// Mean normalised return of the task demos (the "medium expert" level, DESIGN §4).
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
    let seed = derive_seed(settings.data_seed, SEED_DEMOS);
    let task_data = demos::collect_task_demos(t, settings.task_demos, derive_seed(seed, 0), &cfg)?;
    task_data.save_mcap(dir.join("task.mcap"))?;
    let (rec_data, rec) =
        demos::collect_recovery_demos(t, settings.recovery_demos, derive_seed(seed, 1), &cfg)?;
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

/// Builds a cell's run result from its online report and its two evaluations. The learning curve
/// has one point per finished training episode; returns before/after are the evaluations.
pub fn run_result(
    cell: &CellCtx<'_>,
    report: &RunReport,
    before: &RolloutStats,
    after: &RolloutStats,
    expert_return: f64,
    pretrain_interaction: RealInteraction,
    wall_time_s: f64,
) -> RunResult {
    let mut cumulative = 0u64;
    let curve = report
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
    RunResult {
        format: RUN_FORMAT,
        task: cell.task.to_string(),
        method: cell.method.to_string(),
        seed: cell.seed,
        env_steps: report.env_steps as u64,
        episodes: report.episodes.len() as u64,
        failure_episodes: cumulative,
        initial_return: before.mean_return,
        final_return: after.mean_return,
        initial_normalized_return: normalize_return(before.mean_return, expert_return),
        normalized_return: normalize_return(after.mean_return, expert_return),
        expert_return,
        curve,
        wall_time_s,
        pretrain_interaction,
        pretrain_quality: None,
    }
}

/// The FailureBench stage table (see the module docs for what exists yet).
#[derive(Clone, Copy, Debug, Default)]
pub struct FailureBenchStages;

impl FailureBenchStages {
    fn evaluate_policy(
        task: &str,
        policy: &dyn Policy,
        episodes: usize,
        seed: u64,
    ) -> Result<RolloutStats, StageError> {
        let mut env = FailureBench::by_name(task)?;
        Ok(evaluate(
            &mut env as &mut dyn Env,
            policy,
            0.0,
            episodes,
            seed,
        )?)
    }
}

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
                    derive_seed(ctx.settings.data_seed, SEED_PRETRAIN),
                    &mut |m: &str| progress.message(m.to_string()),
                )?;
                Ok(())
            }
            other => Err(format!("unknown preparation stage `{other}`").into()),
        }
    }

    fn finetune(&self, cell: &CellCtx<'_>, progress: &Progress) -> Result<RunResult, StageError> {
        let t0 = Instant::now();
        let expert_return = reference::expert_reference_return(Task::from_name(cell.task)?);
        let seed = derive_seed(cell.settings.data_seed, cell.seed);
        let cfg =
            find_method(cell.method)?.experiment(cell.task, derive_seed(seed, SEED_EXPERIMENT));
        let pretrained = cell.prepared.stage_dir(PRETRAINED_STAGE);
        // The pre-training's own real episodes belong beside this run's failure count; read
        // before fine-tuning so a missing summary fails the cell at once.
        let pretrain = PretrainSummary::load(&pretrained)?;
        let mut ex = build_experiment(&cfg, &pretrained, cell.settings.num_envs)?;
        let episodes = cell.settings.eval_episodes;
        let before = Self::evaluate_policy(
            cell.task,
            ex.learner.policy(),
            episodes,
            derive_seed(seed, SEED_EVAL_BEFORE),
        )?;
        let opts = RunOptions {
            steps: cell.settings.steps as usize,
            seed: derive_seed(seed, SEED_ONLINE),
            expert_return: Some(expert_return as f32),
        };
        let mut reported = 0usize;
        let report = run_online(
            &mut ex.venv,
            ex.learner.as_mut(),
            ex.shield.as_mut(),
            &opts,
            |steps, r| {
                progress.advance((steps - reported) as u64);
                reported = steps;
                progress.message(format!("failure episodes {}", r.failure_episodes()));
            },
        )?;
        report.write(
            &cell.out_dir,
            SUMMARY_WINDOW,
            &[
                ("task", cfg.task.clone()),
                ("method", cfg.method.clone()),
                ("seed", cell.seed.to_string()),
            ],
        )?;
        farl_core::io::write_atomic(
            cell.out_dir.join("config.toml"),
            cfg.to_toml_string().as_bytes(),
        )?;
        let after = Self::evaluate_policy(
            cell.task,
            ex.learner.policy(),
            episodes,
            derive_seed(seed, SEED_EVAL_AFTER),
        )?;
        let mut result = run_result(
            cell,
            &report,
            &before,
            &after,
            expert_return,
            pretrain.handover_interaction,
            t0.elapsed().as_secs_f64(),
        );
        result.pretrain_quality = Some(PretrainQuality::of(&pretrain));
        Ok(result)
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

    #[test]
    fn run_results_count_failures_from_the_report() {
        use farl_algos::runner::EpisodeRecord;
        let ep = |i: usize, steps: usize, ret: f32, failure: bool| EpisodeRecord {
            episode: i,
            env_index: 0,
            env_steps: steps,
            ret,
            normalized_return: None,
            length: 10,
            success: false,
            failure,
            interventions: 0,
            losses: Default::default(),
        };
        let report = RunReport {
            episodes: vec![
                ep(0, 10, 1.0, true),
                ep(1, 20, 2.0, false),
                ep(2, 30, 3.0, true),
            ],
            env_steps: 32,
            ..Default::default()
        };
        let settings = ProfileSettings::preset(Profile::Quick);
        let dir = std::path::PathBuf::from("/x");
        let cell = CellCtx {
            task: "bounded-push",
            method: "farl",
            seed: 1,
            settings: &settings,
            prepared: TaskCtx {
                task: "bounded-push",
                settings: &settings,
                work_dir: dir.clone(),
            },
            out_dir: dir,
        };
        let stats = |m: f64| RolloutStats {
            episodes: 2,
            mean_return: m,
            ..Default::default()
        };
        let spent = RealInteraction {
            episodes: 4,
            steps: 900,
            failure_episodes: 1,
        };
        let r = run_result(&cell, &report, &stats(5.0), &stats(8.0), 10.0, spent, 1.5);
        assert_eq!(r.pretrain_interaction, spent);
        r.validate("test").unwrap();
        assert_eq!(r.failure_episodes, 2);
        assert_eq!(r.episodes, 3);
        let cum: Vec<u64> = r
            .curve
            .iter()
            .map(|p| p.cumulative_failure_episodes)
            .collect();
        assert_eq!(cum, vec![1, 1, 2]);
        assert_eq!(
            (r.initial_normalized_return, r.normalized_return),
            (50.0, 80.0)
        );
        assert_eq!(r.curve[2].normalized_return, 30.0);
    }
}
