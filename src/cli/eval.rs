//! `farl eval --task T --policy DIR [--episodes N] [--stochastic]`: evaluates a saved task
//! policy, pre-trained (a `farl pretrain` folder) or fine-tuned (a `farl finetune --out`
//! folder), on fixed evaluation seeds: success rate, failure episodes and normalised return with
//! its 95% interval.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::Args;
use farl_algos::artifacts::{Manifest, TASK_ACTOR};
use farl_core::stats::Stats;
use farl_core::ActMode;
use farl_envs::{reference, rollout, FailureBench, Task};
use farl_models::checkpoint::Checkpoint;
use farl_models::GaussianPolicy;

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Task the policy is evaluated on; it must be the task the folder was trained for.
    #[arg(long)]
    task: String,
    /// A `farl pretrain` folder or a `farl finetune --out` folder.
    #[arg(long)]
    policy: PathBuf,
    /// Evaluation episodes.
    #[arg(long, default_value_t = 50, value_parser = super::args::count)]
    episodes: usize,
    /// Sample actions from the policy instead of taking its mean action.
    #[arg(long)]
    stochastic: bool,
    /// Base seed of the evaluation episodes (the bench's evaluations use their own).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print the result as JSON.
    #[arg(long)]
    json: bool,
}

/// What an evaluation measured.
#[derive(Debug, serde::Serialize)]
struct Evaluation {
    task: String,
    policy: PathBuf,
    mode: &'static str,
    episodes: usize,
    success_rate: f64,
    failure_episodes: usize,
    failures_by_kind: std::collections::BTreeMap<farl_core::FailureKind, usize>,
    normalized_return: f64,
    normalized_return_ci95: f64,
    mean_return: f64,
}

/// The checkpoint of the task policy in `dir`, after checking the task `dir` was trained for.
fn policy_checkpoint(dir: &Path, task: &str) -> anyhow::Result<PathBuf> {
    if dir.join("manifest.json").is_file() {
        Manifest::load(dir)?.check_task(task, dir)?;
        return Ok(dir.join(TASK_ACTOR));
    }
    let config = dir.join("config.toml");
    if config.is_file() && dir.join("policy").join(TASK_ACTOR).is_file() {
        let cfg = farl_core::ExperimentConfig::from_file(&config)?;
        if cfg.task != task {
            bail!(
                "{} was fine-tuned on `{}`, not `{task}`",
                dir.display(),
                cfg.task
            );
        }
        return Ok(dir.join("policy").join(TASK_ACTOR));
    }
    bail!(
        "{} is neither a `farl pretrain` folder (manifest.json) nor a `farl finetune --out` folder (config.toml and policy/{TASK_ACTOR})",
        dir.display()
    )
}

fn evaluate(args: &EvalArgs) -> anyhow::Result<Evaluation> {
    let task = Task::from_name(&args.task)?;
    let ckpt = policy_checkpoint(&args.policy, &args.task)?;
    let policy =
        GaussianPolicy::load(&ckpt).with_context(|| format!("loading {}", ckpt.display()))?;
    let mut env = FailureBench::by_name(&args.task)?;
    let mode = if args.stochastic {
        ActMode::Sample
    } else {
        ActMode::Mean
    };
    let episodes = rollout::evaluate_episodes(&mut env, &policy, mode, args.episodes, args.seed)?;
    let summary = rollout::RolloutStats::of(&episodes);
    let expert = reference::expert_reference_return(task);
    let normalized: Vec<f64> = episodes
        .iter()
        .map(|e| 100.0 * e.ret as f64 / expert)
        .collect();
    let stats = Stats::of(&normalized).context("no evaluation episode")?;
    Ok(Evaluation {
        task: args.task.clone(),
        policy: args.policy.clone(),
        mode: if args.stochastic { "sampled" } else { "mean" },
        episodes: summary.episodes,
        success_rate: summary.success_rate,
        failure_episodes: summary.failure_episodes,
        failures_by_kind: summary.failures_by_kind,
        normalized_return: stats.mean,
        normalized_return_ci95: stats.ci95(),
        mean_return: summary.mean_return,
    })
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let e = evaluate(&args)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&e)?);
        return Ok(());
    }
    println!(
        "{} on {} ({} action, {} episodes)",
        e.policy.display(),
        e.task,
        e.mode,
        e.episodes
    );
    println!(
        "  normalised return {:.1} ± {:.1} (95% interval)  success {:.2}  failure episodes {}/{}{}",
        e.normalized_return,
        e.normalized_return_ci95,
        e.success_rate,
        e.failure_episodes,
        e.episodes,
        super::args::by_kind(&e.failures_by_kind)
    );
    Ok(())
}
