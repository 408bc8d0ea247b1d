//! `farl pretrain --task T --data DIR --out DIR [--config FILE]`: the offline phase (task policy,
//! failure demos from the pre-trained policy when DIR has none, every critic and recovery the
//! config lists, each critic calibrated and judged), with a progress spinner per stage and a
//! summary at the end. A plugin registered in the calling binary is trained when the config
//! names it.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use farl_algos::pretrain::{fmt_auc, pretrain, PretrainConfig, PretrainSummary};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Args, Debug)]
pub struct PretrainArgs {
    /// Task (env registry name).
    #[arg(long)]
    task: String,
    /// Folder of `farl collect` datasets (*.mcap: task and recovery demos, failure demos optional).
    #[arg(long)]
    data: PathBuf,
    /// Output folder of the pre-trained artifacts.
    #[arg(long)]
    out: PathBuf,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// TOML file with `PretrainConfig` keys: the components to train and their budgets.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(args: PretrainArgs) -> anyhow::Result<()> {
    let cfg = match &args.config {
        Some(p) => PretrainConfig::from_toml_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            &p.display().to_string(),
        )?,
        None => PretrainConfig::default(),
    };
    super::args::output_dir(&args.out)?;
    let bar = if args.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new_spinner()
    };
    bar.set_style(ProgressStyle::with_template("{spinner} [{elapsed}] {msg}").expect("template"));
    bar.enable_steady_tick(std::time::Duration::from_millis(200));
    let start = Instant::now();
    let s = pretrain(
        &args.task,
        &args.data,
        &args.out,
        &cfg,
        args.seed,
        &mut |m| {
            let line = format!("[{:>6.1}s] {m}", start.elapsed().as_secs_f64());
            // indicatif draws nothing when stderr is not a terminal; keep the log in files too.
            if std::io::stderr().is_terminal() {
                bar.println(line);
            } else if !args.json {
                eprintln!("{line}");
            }
            bar.set_message(m.to_string());
        },
    )?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    print_summary(&s, &args);
    Ok(())
}

fn print_summary(s: &PretrainSummary, args: &PretrainArgs) {
    println!("pre-trained {} into {}", s.task, args.out.display());
    println!(
        "  task policy: normalised return {:.1} vs task demos {:.1} ({} demos); success {:.2}; failure episodes {}/{}",
        s.policy_normalized_return,
        s.task_demo_normalized_return,
        s.task_demo_episodes,
        s.policy_success_rate,
        s.policy_failure_episodes,
        s.eval_episodes
    );
    println!(
        "    sampled actions (as fine-tuning runs it): normalised return {:.1}, failure episodes {}/{}; headroom to the expert (100): {:.1}",
        s.policy_sampled_normalized_return,
        s.policy_sampled_failure_episodes,
        s.eval_episodes,
        100.0 - s.policy_normalized_return
    );
    let h = s.handover_interaction;
    if h.episodes > 0 {
        println!(
            "  hand-over tie-break: {} real episodes ({} steps), {} with a failure, outside any fine-tuning budget",
            h.episodes, h.steps, h.failure_episodes
        );
    }
    println!("  recovery demos: {} transitions", s.recovery_transitions);
    println!(
        "  failure demos: {} transitions{}",
        s.failure_transitions,
        if s.failure_collected_here {
            " (collected with the pre-trained policy + noise)"
        } else {
            ""
        }
    );
    for c in &s.critics {
        let (h, cal) = (&c.heldout, &c.calibration);
        println!(
            "  critic `{}` on held-out failure data: ROC-AUC {} ({} failures; {} of {} steps precede one within {}); ε_safe {:.4} (TPR {:.2}, FPR {:.3})",
            c.name,
            fmt_auc(h.roc_auc, h.roc_auc_ci95),
            h.failures,
            h.positives,
            h.steps,
            c.label_horizon,
            cal.threshold,
            cal.tpr,
            cal.fpr
        );
        if let Some(f) = &c.fresh {
            println!(
                "    on fresh failure data ({} failures, collected only to judge it): ROC-AUC {}",
                f.failures,
                fmt_auc(f.roc_auc, f.roc_auc_ci95)
            );
        }
    }
    let secs: Vec<String> = s
        .seconds
        .iter()
        .map(|(k, v)| format!("{k} {v:.0}s"))
        .collect();
    println!("  time: {}", secs.join(", "));
}
