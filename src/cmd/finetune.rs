//! `farl finetune --task T --method M --pretrained DIR --steps N --seed S --out DIR`: online
//! fine-tuning of the pre-trained task policy with a method from `farl_algos::methods` (or a full
//! experiment config with `--config`), writing per-episode metrics to `--out`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use farl_algos::finetune::{finetune, SUMMARY_WINDOW};
use farl_algos::methods::find_method;
use farl_core::ExperimentConfig;
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Args, Debug)]
pub struct FinetuneArgs {
    /// Task (env registry name).
    #[arg(long)]
    task: Option<String>,
    /// Method name (`farl`, `uni-o4`, ...).
    #[arg(long)]
    method: Option<String>,
    /// Experiment config TOML (task, method label, learner/critic/recovery sections); overrides
    /// `--method`'s defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Folder written by `farl pretrain`.
    #[arg(long)]
    pretrained: PathBuf,
    /// Online env steps (summed over envs).
    #[arg(long, default_value_t = 200_000)]
    steps: usize,
    /// Master seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Parallel envs in the VecEnv.
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// ε_safe of the shield's critic (shielded methods only).
    #[arg(long)]
    epsilon_safe: Option<f64>,
    /// Output folder for metrics.mcap, episodes.csv, summary.json, config.toml, the policy.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(args: FinetuneArgs) -> anyhow::Result<()> {
    let mut cfg = match (&args.config, &args.method) {
        (Some(path), _) => ExperimentConfig::from_file(path)?,
        (None, Some(m)) => {
            let task = args
                .task
                .as_deref()
                .context("--task is required with --method")?;
            find_method(m)?.experiment(task, args.seed)
        }
        (None, None) => anyhow::bail!("give --method NAME or --config FILE"),
    };
    if let Some(t) = &args.task {
        cfg.task = t.clone();
    }
    cfg.seed = args.seed;
    if let Some(eps) = args.epsilon_safe {
        let critic = cfg
            .critic
            .as_mut()
            .with_context(|| format!("method `{}` has no shield to set ε_safe on", cfg.method))?;
        critic
            .config
            .insert("threshold".into(), toml::Value::Float(eps));
    }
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
    let report = finetune(
        &cfg,
        &args.pretrained,
        args.steps,
        args.envs,
        args.out.as_deref(),
        |steps, r| {
            bar.set_position(steps as u64);
            let recent = r.episodes.iter().rev().take(SUMMARY_WINDOW);
            let (n, sum) = recent.fold((0, 0.0), |(n, s), e| (n + 1, s + e.ret));
            bar.set_message(format!(
                "{} {} | return {:.1} | failure eps {} | shield {}",
                cfg.task,
                cfg.method,
                sum / (n.max(1) as f32),
                r.failure_episodes(),
                r.episodes
                    .iter()
                    .map(|e| e.interventions as u64)
                    .sum::<u64>()
            ));
        },
    )?;
    bar.finish_and_clear();
    let s = report.summary(SUMMARY_WINDOW);
    if args.json {
        let mut v = serde_json::to_value(&s)?;
        v["task"] = cfg.task.clone().into();
        v["method"] = cfg.method.clone().into();
        v["seed"] = cfg.seed.into();
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "task {}  method {}  seed {}",
            cfg.task, cfg.method, cfg.seed
        );
        println!(
            "  env steps {}  episodes {}  failure episodes {}  shield interventions {}",
            s.env_steps, s.episodes, s.failure_episodes, s.interventions
        );
        let norm = |v: Option<f32>| v.map_or("-".to_string(), |x| format!("{x:.1}"));
        println!(
            "  return: initial {:.1}  final {:.1} (normalised {})  over {} episodes",
            s.initial_return,
            s.final_return,
            norm(s.final_normalized_return),
            s.final_window
        );
        println!(
            "  throughput {:.0} env steps/s (shield and updates included)",
            s.steps_per_sec
        );
        if let Some(dir) = &args.out {
            println!("  wrote {}", dir.display());
        }
    }
    Ok(())
}
