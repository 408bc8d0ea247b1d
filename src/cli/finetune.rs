//! `farl finetune --task T --method M --pretrained DIR --steps N --seed S --out DIR`: online
//! fine-tuning of the pre-trained task policy with a method from `farl_algos::methods` (or a full
//! experiment config with `--config`, whose `[env]` may name another env plugin such as `robot`),
//! through the same function a `farl bench` cell runs. With `--out`, the run's metrics, config,
//! policy and (when evaluated) its run file `result.json` are written there.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use farl_algos::finetune::{PeriodicEvalRequest, SessionMode, SUMMARY_WINDOW};
use farl_algos::methods::find_method;
use farl_algos::runner::RunReport;
use farl_core::ExperimentConfig;
use indicatif::{ProgressBar, ProgressStyle};

use super::args::{count, non_negative};
use crate::bench::stages::{run_cell, CellBudget};

#[derive(Args, Debug)]
pub struct FinetuneArgs {
    /// Task (env registry name).
    #[arg(long)]
    task: Option<String>,
    /// Method name (`farl`, `uni-o4`, ...).
    #[arg(long)]
    method: Option<String>,
    /// Experiment config TOML (task, method label, env, learner/critic/recovery sections);
    /// overrides `--method`'s defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Folder written by `farl pretrain`.
    #[arg(long)]
    pretrained: PathBuf,
    /// Online env steps (summed over envs).
    #[arg(long, default_value_t = 200_000, value_parser = count)]
    steps: usize,
    /// Also stop after this many finished episodes (a session on an arm: `--episodes 50`;
    /// `--steps` still caps it).
    #[arg(long, value_parser = count)]
    episodes: Option<usize>,
    /// The run's index under the data seed (`farl bench`'s seed-<k>; default: the config's, else 0).
    #[arg(long)]
    seed: Option<u64>,
    /// The data seed the pre-training was made with (default: the config's, else 0).
    #[arg(long)]
    data_seed: Option<u64>,
    /// Parallel envs (default: 16, or as many as the env allows side by side: 1 for a robot).
    #[arg(long, value_parser = count)]
    envs: Option<usize>,
    /// Mean-action evaluation episodes before and after fine-tuning (default: 10; 0 for an env
    /// that runs one at a time).
    #[arg(long)]
    eval_episodes: Option<usize>,
    /// Also evaluate the mean action every this many env steps while learning, on an env of
    /// its own (outside the step budget and steps/s; not on a robot). Off by default.
    #[arg(long, value_parser = count)]
    eval_every: Option<usize>,
    /// Episodes of each of those evaluations.
    #[arg(long, default_value_t = 50, value_parser = count)]
    eval_every_episodes: usize,
    /// ε_safe of the shield's critic (shielded methods only).
    #[arg(long, value_parser = non_negative)]
    epsilon_safe: Option<f32>,
    /// Output folder for metrics.mcap, episodes.csv, summary.json, config.toml, result.json, the
    /// policy, and the resumable session (`session/`: saved after every episode with one env,
    /// after an update at most every 30 s with several).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue the session saved in `--out` (after Ctrl-C, a crash or a kill) with the same
    /// experiment; `--steps` and `--episodes` may grow.
    #[arg(long, requires = "out")]
    resume: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

/// The experiment the flags describe.
fn experiment(args: &FinetuneArgs) -> anyhow::Result<ExperimentConfig> {
    let mut cfg = match (&args.config, &args.method) {
        (Some(path), _) => ExperimentConfig::from_file(path)?,
        (None, Some(m)) => {
            let task = args
                .task
                .as_deref()
                .context("--task is required with --method")?;
            find_method(m)?.experiment(task, 0)
        }
        (None, None) => anyhow::bail!("give --method NAME or --config FILE"),
    };
    if let Some(t) = &args.task {
        cfg.task = t.clone();
    }
    cfg.seed = args.seed.unwrap_or(cfg.seed);
    cfg.data_seed = args.data_seed.unwrap_or(cfg.data_seed);
    if let Some(eps) = args.epsilon_safe {
        let critic = cfg
            .critic
            .as_mut()
            .with_context(|| format!("method `{}` has no shield to set ε_safe on", cfg.method))?;
        critic
            .config
            .insert("threshold".into(), toml::Value::Float(eps as f64));
    }
    Ok(cfg)
}

fn progress_bar(args: &FinetuneArgs, cfg: &ExperimentConfig) -> ProgressBar {
    let bar = if args.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(args.steps as u64)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} {msg} [{bar:30}] {pos}/{len} steps ({per_sec}, eta {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_message(format!("{} {}", cfg.task, cfg.method));
    bar
}

fn show_progress(bar: &ProgressBar, cfg: &ExperimentConfig, steps: usize, r: &RunReport) {
    bar.set_position(steps as u64);
    let recent = r.episodes.iter().rev().take(SUMMARY_WINDOW);
    let (n, sum) = recent.fold((0, 0.0), |(n, s), e| (n + 1, s + e.ret));
    let shield: u64 = r.episodes.iter().map(|e| e.interventions as u64).sum();
    bar.set_message(format!(
        "{} {} | return {:.1} | failure eps {} | shield {shield}",
        cfg.task,
        cfg.method,
        sum / (n.max(1) as f32),
        r.failure_episodes(),
    ));
}

pub fn run(args: FinetuneArgs) -> anyhow::Result<()> {
    let cfg = experiment(&args)?;
    if let Some(dir) = &args.out {
        super::args::output_dir(dir)?;
    }
    let session = session_mode(&args)?;
    super::interrupt::install();
    let bar = progress_bar(&args, &cfg);
    let budget = CellBudget {
        steps: args.steps,
        episodes: args.episodes,
        num_envs: args.envs,
        eval_episodes: args.eval_episodes,
        periodic_eval: args.eval_every.map(|every_steps| PeriodicEvalRequest {
            every_steps,
            episodes: args.eval_every_episodes,
        }),
    };
    let run = run_cell(
        &cfg,
        &args.pretrained,
        &budget,
        args.out.as_deref(),
        (Some(super::interrupt::requested), session),
        |steps, r| show_progress(&bar, &cfg, steps, r),
    )
    .map_err(|e| anyhow::anyhow!(e))?;
    bar.finish_and_clear();
    let s = run.outcome.report.summary(SUMMARY_WINDOW);
    if args.json {
        let mut v = serde_json::to_value(&s)?;
        v["task"] = cfg.task.clone().into();
        v["method"] = cfg.method.clone().into();
        v["seed"] = cfg.seed.into();
        v["data_seed"] = cfg.data_seed.into();
        if let Some(r) = &run.result {
            v["initial_normalized_return"] = r.initial_normalized_return.into();
            v["normalized_return"] = r.normalized_return.into();
        }
        v["evaluations"] = serde_json::to_value(&run.outcome.report.evaluations)?;
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!(
        "task {}  method {}  seed {} (data seed {})",
        cfg.task, cfg.method, cfg.seed, cfg.data_seed
    );
    println!(
        "  env steps {}  episodes {}  failure episodes {}{}  failure state-action pairs {}  shield interventions {}",
        s.env_steps,
        s.episodes,
        s.failure_episodes,
        super::args::by_kind(&s.failures_by_kind),
        s.failure_steps,
        s.interventions
    );
    let norm = |v: Option<f32>| v.map_or("-".to_string(), |x| format!("{x:.1}"));
    if s.final_window == 0 {
        println!(
            "  no training episode finished within {} steps",
            s.env_steps
        );
    } else {
        println!(
            "  training return: first {:.1}  last {:.1} (normalised {})  over {} episodes",
            s.initial_return,
            s.final_return,
            norm(s.final_normalized_return),
            s.final_window
        );
    }
    if let Some(r) = &run.result {
        println!(
            "  evaluation (mean action): normalised return {:.1} before → {:.1} after",
            r.initial_normalized_return, r.normalized_return
        );
    }
    let evals = &run.outcome.report.evaluations;
    if let (Some(first), Some(last)) = (evals.first(), evals.last()) {
        let norm = |e: &farl_algos::runner::EvalPoint| {
            e.normalized_return
                .zip(e.normalized_ci95)
                .map_or(format!("{:.1} (raw)", e.mean_return), |(v, ci)| {
                    format!("{v:.1} ± {ci:.1}")
                })
        };
        println!(
            "  periodic evaluation (mean action, {} points of {} episodes): {} at step {} → {} at step {}",
            evals.len(),
            last.episodes,
            norm(first),
            first.env_steps,
            norm(last),
            last.env_steps
        );
    }
    println!(
        "  throughput {:.0} env steps/s (shield and updates included)",
        s.steps_per_sec
    );
    if let Some(dir) = &args.out {
        println!("  wrote {}", dir.display());
    }
    anyhow::ensure!(
        !run.outcome.report.interrupted,
        "interrupted after {} episodes ({} env steps); the run so far is written{}",
        s.episodes,
        s.env_steps,
        args.out.as_ref().map_or(String::new(), |d| format!(
            " in {}; the same command with --resume continues it from its last saved episode",
            d.display()
        ))
    );
    Ok(())
}

/// The run's session: kept wherever there is an output folder; resumed with `--resume`, whose
/// starting point is told before any work.
fn session_mode(args: &FinetuneArgs) -> anyhow::Result<SessionMode> {
    let Some(out) = &args.out else {
        return Ok(SessionMode::Off);
    };
    if !args.resume {
        return Ok(SessionMode::Start);
    }
    let dir = out.join(farl_algos::session::SESSION_DIR);
    let point = farl_algos::session::saved_point(&dir)?
        .with_context(|| format!("{} holds no saved session to resume", out.display()))?;
    eprintln!(
        "resuming the session in {} after episode {} ({} env steps)",
        out.display(),
        point.episodes,
        point.env_steps
    );
    Ok(SessionMode::Resume)
}
