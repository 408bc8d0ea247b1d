//! `farl data info FILE.mcap [--json]`: counts, per-kind episodes, cost-1 fraction, observation
//! statistics of a dataset.

use std::path::PathBuf;

use clap::{Args, Subcommand};
use farl_core::Dataset;

#[derive(Args, Debug)]
pub struct DataArgs {
    #[command(subcommand)]
    command: DataCommand,
}

#[derive(Subcommand, Debug)]
enum DataCommand {
    /// Summary statistics of a dataset file.
    Info {
        /// The MCAP dataset.
        file: PathBuf,
        /// Print the statistics as JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(args: DataArgs) -> anyhow::Result<()> {
    match args.command {
        DataCommand::Info { file, json } => {
            let data = Dataset::load_mcap(&file)?;
            let s = data.stats();
            if json {
                println!("{}", serde_json::to_string_pretty(&s)?);
                return Ok(());
            }
            println!("{} (task {})", file.display(), s.task);
            if let Some(v) = data.benchmark_version() {
                println!("  benchmark version {v}");
            }
            for (k, v) in data.recording() {
                println!("  recorded {k:<16} {v}");
            }
            println!("  transitions       {}", s.transitions);
            println!("  episodes          {}", s.episodes);
            for (kind, n) in &s.episodes_per_kind {
                println!("    {kind:<15} {n}");
            }
            println!("  failure episodes  {}", s.failure_episodes);
            println!("  cost-1 fraction   {:.4}", s.cost_fraction);
            println!("  mean return       {:.2}", s.mean_return);
            println!("  obs dims          {}", s.obs_mean.len());
            for (i, (m, sd)) in s.obs_mean.iter().zip(&s.obs_std).enumerate() {
                println!("    obs[{i:2}] mean {m:9.4} std {sd:9.4}");
            }
        }
    }
    Ok(())
}
