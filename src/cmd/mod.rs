//! Subcommands of the `farl` CLI (DESIGN §6). Each lives in its own module; this file only wires
//! them into clap.

mod bench;
mod collect;
mod data;
mod env;
mod finetune;
mod list;
mod pretrain;
mod robot;
mod run;

use clap::{Parser, Subcommand};

/// farl: failure-aware offline-to-online RL for robot manipulation.
#[derive(Parser, Debug)]
#[command(name = "farl", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List registered plugins (envs, critics, recoveries, learners, robots).
    List(list::ListArgs),
    /// The main job: `bench --profile quick` on one task with every method, then the table.
    Run(run::RunArgs),
    /// The paper's experiments: run the pipeline, aggregate run files into tables and figures, or
    /// emit a Slurm sweep.
    Bench(Box<bench::BenchArgs>),
    /// FailureBench envs: `bench`, `rollout`, `render`.
    Env(env::EnvArgs),
    /// Collect demonstrations (task, recovery, failure) into an MCAP dataset.
    Collect(collect::CollectArgs),
    /// Inspect datasets: `info`.
    Data(data::DataArgs),
    /// Real arms: the mock Franka server, driving tasks through RobotEnv, the 1 kHz loop benchmark.
    Robot(robot::RobotArgs),
    /// Offline pre-training: task policy, recovery policy, world model (the FARL offline phase).
    Pretrain(pretrain::PretrainArgs),
    /// Online fine-tuning of the pre-trained task policy with a method (farl, uni-o4, ...).
    Finetune(finetune::FinetuneArgs),
}

/// Dispatches a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::List(args) => list::run(args),
        Command::Run(args) => run::run(args),
        Command::Bench(args) => bench::run(*args),
        Command::Env(args) => env::run(args),
        Command::Collect(args) => collect::run(args),
        Command::Data(args) => data::run(args),
        Command::Robot(args) => robot::run(args),
        Command::Pretrain(args) => pretrain::run(args),
        Command::Finetune(args) => finetune::run(args),
    }
}
