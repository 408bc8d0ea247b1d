//! The real stage table of `farl bench` on FailureBench: what each stage of the pipeline does, by
//! calling farl-envs (scripted policies, rollouts) and farl-algos (fine-tuning). The orchestration
//! lives in [`super::pipeline`]; this file only composes the crates' public functions.
//!
//! Stages per task, in order:
//! - `expert`: the scripted expert evaluated on [`ProfileSettings::eval_episodes`] episodes; its
//!   mean return is the normalisation reference (expert = 100, DESIGN §1);
//! - then, per method × seed, a cell: the method's experiment built from the pre-trained
//!   artifacts (`farl_algos::finetune::build_experiment`), the task policy evaluated, fine-tuned
//!   online (`farl_algos::runner::run_online`, metrics written to the cell folder), and evaluated
//!   again.
//!
//! Not yet here (the crates do not provide them yet, issues 5 and 6): collecting the task,
//! recovery and failure demonstrations and pre-training (Uni-O4, recovery policy, world model,
//! q-safe). [`PRETRAINED_STAGE`] names the folder the cells read the pre-trained artifacts from,
//! so adding those stages is adding entries to [`FailureBenchStages::prepare_stages`].

use std::time::Instant;

use farl_algos::finetune::{build_experiment, SUMMARY_WINDOW};
use farl_algos::methods::{find_method, METHODS as ALGO_METHODS};
use farl_algos::runner::{run_online, RunOptions, RunReport};
use farl_core::rng::derive_seed;
use farl_core::{Env, Policy};
use farl_envs::rollout::{evaluate, RolloutStats};
use farl_envs::{scripted, FailureBench, Task};
use serde::{Deserialize, Serialize};

use super::pipeline::{CellCtx, Progress, StageError, Stages, TaskCtx};
use super::results::{normalize_return, CurvePoint, RunResult, RUN_FORMAT};
use super::ProfileSettings;

/// Stage evaluating the scripted expert.
pub const EXPERT_STAGE: &str = "expert";
/// File of the expert reference inside its stage folder.
pub const EXPERT_FILE: &str = "expert.json";
/// Stage folder the cells load pre-trained artifacts from (`farl_algos::artifacts::Manifest`).
pub const PRETRAINED_STAGE: &str = "pretrain";

/// Streams of [`derive_seed`] so every stochastic part of a cell has its own seed.
const SEED_EXPERIMENT: u64 = 1;
const SEED_EVAL_BEFORE: u64 = 2;
const SEED_EVAL_AFTER: u64 = 3;
const SEED_ONLINE: u64 = 4;

/// The scripted expert's numbers on a task: the normalisation reference.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertReference {
    /// Task.
    pub task: String,
    /// Evaluation episodes.
    pub episodes: usize,
    /// Mean return (normalised return 100).
    pub mean_return: f64,
    /// Fraction of episodes that succeeded.
    pub success_rate: f64,
    /// Episodes with a failure (the expert should have none).
    pub failure_episodes: usize,
}

/// Evaluates the scripted expert of `task` (no action noise) over `episodes` episodes.
pub fn expert_reference(
    task: &str,
    episodes: usize,
    seed: u64,
) -> farl_core::Result<ExpertReference> {
    let t = Task::from_name(task)?;
    let mut env = FailureBench::by_name(task)?;
    let expert = scripted::expert(t);
    let stats = evaluate(&mut env, expert.as_ref(), 0.0, episodes, seed)?;
    Ok(ExpertReference {
        task: task.to_string(),
        episodes,
        mean_return: stats.mean_return,
        success_rate: stats.success_rate,
        failure_episodes: stats.failure_episodes,
    })
}

/// Reads a task's expert reference written by the `expert` stage.
pub fn read_expert(ctx: &TaskCtx<'_>) -> Result<ExpertReference, StageError> {
    let path = ctx.stage_dir(EXPERT_STAGE).join(EXPERT_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| farl_core::Error::io(&path, e))?;
    let r: ExpertReference =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    if !(r.mean_return.is_finite() && r.mean_return > 0.0) {
        return Err(format!(
            "{}: expert mean return {} cannot normalise returns",
            path.display(),
            r.mean_return
        )
        .into());
    }
    Ok(r)
}

/// Builds a cell's run result from its online report and its two evaluations. The learning curve
/// has one point per finished training episode; returns before/after are the evaluations.
pub fn run_result(
    cell: &CellCtx<'_>,
    report: &RunReport,
    before: &RolloutStats,
    after: &RolloutStats,
    expert_return: f64,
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
        vec![EXPERT_STAGE]
    }

    fn methods(&self) -> Vec<String> {
        ALGO_METHODS.iter().map(|m| m.name.to_string()).collect()
    }

    fn prepare_cost(&self, stage: &str, s: &ProfileSettings) -> u64 {
        match stage {
            // Scripted rollouts of full-length episodes: cheap next to fine-tuning.
            EXPERT_STAGE => (s.eval_episodes as u64 * 500) / 10,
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
            EXPERT_STAGE => {
                let r =
                    expert_reference(ctx.task, ctx.settings.eval_episodes, ctx.settings.data_seed)?;
                progress.message(format!(
                    "expert return {:.1}, success {:.0}%",
                    r.mean_return,
                    100.0 * r.success_rate
                ));
                let text = serde_json::to_string_pretty(&r).expect("serialises");
                farl_core::io::write_atomic(
                    ctx.stage_dir(EXPERT_STAGE).join(EXPERT_FILE),
                    text.as_bytes(),
                )?;
                Ok(())
            }
            other => Err(format!("unknown preparation stage `{other}`").into()),
        }
    }

    fn finetune(&self, cell: &CellCtx<'_>, progress: &Progress) -> Result<RunResult, StageError> {
        let t0 = Instant::now();
        let expert = read_expert(&cell.prepared)?;
        let seed = derive_seed(cell.settings.data_seed, cell.seed);
        let cfg =
            find_method(cell.method)?.experiment(cell.task, derive_seed(seed, SEED_EXPERIMENT));
        let pretrained = cell.prepared.stage_dir(PRETRAINED_STAGE);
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
            expert_return: Some(expert.mean_return as f32),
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
        Ok(run_result(
            cell,
            &report,
            &before,
            &after,
            expert.mean_return,
            t0.elapsed().as_secs_f64(),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::pipeline::{run, Only, Plan, Profile};

    #[test]
    fn the_expert_stage_runs_for_real_through_the_pipeline_and_resumes() {
        let dir = tempfile::tempdir().unwrap();
        let mut settings = ProfileSettings::preset(Profile::Quick);
        settings.eval_episodes = 3;
        let plan = Plan {
            tasks: vec!["bounded-push".into(), "bounded-soccer".into()],
            methods: vec!["farl".into()],
            seeds: vec![0],
            settings,
            jobs: 2,
            only: Only::Prepare,
        };
        let s = run(dir.path(), &plan, &FailureBenchStages, false).unwrap();
        assert_eq!(s.ran.len(), 2);
        let path = dir.path().join("work/bounded-push/expert/expert.json");
        let r: ExpertReference =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!((r.task.as_str(), r.episodes), ("bounded-push", 3));
        assert!(r.mean_return.is_finite() && r.mean_return > 0.0, "{r:?}");
        // Same seed, same reference (deterministic physics and policy).
        let again = expert_reference("bounded-push", 3, 0).unwrap();
        assert_eq!(again, r);
        let s = run(dir.path(), &plan, &FailureBenchStages, false).unwrap();
        assert!(s.ran.is_empty() && s.skipped.len() == 2, "{s:?}");
    }

    #[test]
    fn unknown_tasks_fail_the_stage_with_the_task_list() {
        let err = expert_reference("bounded-pull", 1, 0)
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
        let r = run_result(&cell, &report, &stats(5.0), &stats(8.0), 10.0, 1.5);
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
