//! `farl pretrain --task T --data DIR --out DIR`: the offline phase (task policy, recovery policy,
//! failure demos from the pre-trained policy when DIR has none, world model, critic check), with
//! a progress spinner per stage and a summary at the end.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use farl_algos::pretrain::{pretrain, PretrainConfig};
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
    /// TOML file with `PretrainConfig` keys (budgets of every stage).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(args: PretrainArgs) -> anyhow::Result<()> {
    let cfg: PretrainConfig = match &args.config {
        Some(p) => toml::from_str(&std::fs::read_to_string(p)?)
            .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?,
        None => PretrainConfig::default(),
    };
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
    let h = s.handover_interaction;
    if h.episodes > 0 {
        println!(
            "  hand-over tie-break: {} real episodes ({} steps), {} with a failure, outside any fine-tuning budget",
            h.episodes, h.steps, h.failure_episodes
        );
    }
    println!(
        "  recovery policy: trained on {} transitions",
        s.recovery_transitions
    );
    println!(
        "  failure demos: {} transitions{}",
        s.failure_transitions,
        if s.failure_collected_here {
            " (collected with the pre-trained policy + noise)"
        } else {
            ""
        }
    );
    println!(
        "  world-model critic on held-out failure data: ROC-AUC {}{} ({} failures; {} of {} steps precede one within H); ε_safe {:.3} (TPR {:.2}, FPR {:.3})",
        s.critic_roc_auc.map_or("n/a".to_string(), |a| format!("{a:.3}")),
        s.critic_roc_auc_ci95
            .map_or(String::new(), |[lo, hi]| format!(" (95% CI {lo:.3}–{hi:.3})")),
        s.critic_heldout_failures,
        s.critic_heldout_positives,
        s.critic_heldout_steps,
        s.epsilon_safe,
        s.critic_tpr,
        s.critic_fpr
    );
    if let Some(a) = s.critic_fresh_roc_auc {
        println!(
            "  the same critic on fresh failure data ({} failures, collected only to judge it): ROC-AUC {a:.3}{}",
            s.critic_fresh_failures,
            s.critic_fresh_roc_auc_ci95
                .map_or(String::new(), |[lo, hi]| format!(" (95% CI {lo:.3}–{hi:.3})")),
        );
    }
    let secs: Vec<String> = s
        .seconds
        .iter()
        .map(|(k, v)| format!("{k} {v:.0}s"))
        .collect();
    println!("  time: {}", secs.join(", "));
    Ok(())
}
