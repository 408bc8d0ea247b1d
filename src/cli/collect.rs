//! `farl collect --task T --kind task|recovery|failure --out FILE.mcap`: demonstrations
//! (docs/failurebench.md). Failure demos deploy the pre-trained task policy (`--pretrained DIR`) plus noise.
//!
//! With `--teleop DEVICE` a person (or the `scripted` device) drives the hand instead, through
//! the env of `--config FILE` (its `task` and `[env]`: e.g. the `robot` env on an arm) or of the
//! simulated `--task`; see docs/hardware.md, "Recording demonstrations".

use std::path::PathBuf;

use clap::Args;
use farl_core::DemoKind;
use farl_envs::demos::{self, DemoConfig};
use farl_envs::Task;

#[derive(Args, Debug)]
pub struct CollectArgs {
    /// Task name (with `--config`: the config's `task`).
    #[arg(long, required_unless_present = "config")]
    pub(super) task: Option<String>,
    /// Experiment config whose `task` and `[env]` section give the env to record through (e.g.
    /// the `robot` env); needs `--teleop`.
    #[arg(long, requires = "teleop")]
    pub(super) config: Option<PathBuf>,
    /// Record by teleoperation with this device: keyboard, gamepad, spacemouse or scripted
    /// (`--episodes` kept episodes; default 20).
    #[arg(long)]
    pub(super) teleop: Option<String>,
    /// task, recovery or failure.
    #[arg(long)]
    pub(super) kind: String,
    /// Output MCAP file.
    #[arg(long)]
    pub(super) out: PathBuf,
    /// Episodes (task: `farl_envs::demos::TASK_DEMO_EPISODES` = 100, five times the paper's 20, see
    /// there; recovery: 120 as in the paper).
    #[arg(long, value_parser = super::args::count)]
    pub(super) episodes: Option<usize>,
    /// Transitions to keep (failure; default 20000).
    #[arg(long, default_value_t = 20_000, value_parser = super::args::count)]
    pub(super) transitions: usize,
    /// Base seed.
    #[arg(long, default_value_t = 0)]
    pub(super) seed: u64,
    /// Action noise (default: the task's task-demo σ for task demos, see
    /// `farl_envs::demos::task_demo_noise`; 0.5 for near-failure search and failure demos).
    #[arg(long, value_parser = super::args::non_negative)]
    pub(super) noise: Option<f32>,
    /// Failure demos: folder of `farl pretrain` artifacts whose task policy (plus noise) is deployed.
    #[arg(long)]
    pub(super) pretrained: Option<PathBuf>,
}

pub fn run(args: CollectArgs) -> anyhow::Result<()> {
    let kind: DemoKind = args.kind.parse().map_err(anyhow::Error::msg)?;
    super::args::output_file(&args.out, "mcap")?;
    if let Some(device) = &args.teleop {
        let data = super::teleop::record(&args, device, kind)?;
        return written(&args.out, &data);
    }
    let task = Task::from_name(args.task.as_deref().unwrap_or_default())?;
    let mut cfg = DemoConfig::for_task(task);
    if let Some(n) = args.noise {
        cfg.task_noise = n;
        cfg.near_failure_noise = n;
        cfg.failure_noise = n;
    }
    let data = match kind {
        DemoKind::Task => demos::collect_task_demos(
            task,
            args.episodes.unwrap_or(demos::TASK_DEMO_EPISODES),
            args.seed,
            &cfg,
        )?,
        DemoKind::Recovery => {
            let (d, report) =
                demos::collect_recovery_demos(task, args.episodes.unwrap_or(120), args.seed, &cfg)?;
            println!(
                "scripted recovery avoided the failure from {}/{} near-failure states ({:.0}%)",
                report.avoided,
                report.starts,
                100.0 * report.rate()
            );
            d
        }
        DemoKind::Failure => {
            // Failures of the *offline pre-trained* policy plus noise.
            let dir = args.pretrained.as_ref().ok_or_else(|| {
                anyhow::anyhow!(
                    "--kind failure deploys the pre-trained task policy: pass --pretrained DIR (from `farl pretrain`)"
                )
            })?;
            let policy = farl_algos::artifacts::load_task_policy(dir, task.name())?;
            demos::collect_failure_demos(task, &policy, args.transitions, args.seed, &cfg)?
        }
        DemoKind::Online => {
            anyhow::bail!("`online` transitions come from fine-tuning, not from `farl collect`")
        }
    };
    written(&args.out, &data)
}

/// Saves `data` to `out` and says what was written.
fn written(out: &std::path::Path, data: &farl_core::Dataset) -> anyhow::Result<()> {
    data.save_mcap(out)?;
    let s = data.stats();
    println!(
        "wrote {}: {} transitions, {} episodes, {} with failures, cost-1 fraction {:.4}",
        out.display(),
        s.transitions,
        s.episodes,
        s.failure_episodes,
        s.cost_fraction
    );
    Ok(())
}
