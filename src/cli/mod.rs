//! The `farl` command line as a library: [`main`] is the whole `farl` binary, so a researcher's
//! own binary that depends on farl, registers a plugin and calls [`main`] has every `farl`
//! command with that plugin (`examples/custom_critic.rs` does exactly this). Each subcommand
//! lives in its own module; this file only wires them into clap.

mod args;
mod bench;
mod collect;
mod data;
mod env;
mod eval;
mod finetune;
mod interrupt;
mod list;
mod pretrain;
mod robot;
mod run;
mod teleop;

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
    /// Evaluates a saved task policy (pre-trained or fine-tuned) with a 95% interval.
    Eval(eval::EvalArgs),
}

/// The `farl` binary: parses this process's arguments and runs the command (every plugin linked
/// into the calling binary is available by name).
pub fn main() -> anyhow::Result<()> {
    // A closed stdout (`farl data info FILE | head -5`) ends the process quietly, as Unix tools
    // do, instead of a panic when printing fails.
    #[cfg(unix)]
    // SAFETY: restoring a signal's default disposition at start-up, before any thread exists.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    run(Cli::parse())
}

/// Parses `args` (the first is the program name, as in `std::env::args`) and runs the command;
/// `--help` and a malformed command line are errors carrying clap's text.
pub fn run_from<I, T>(args: I) -> anyhow::Result<()>
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    run(Cli::try_parse_from(args)?)
}

/// Dispatches a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    crate::link_all();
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
        Command::Eval(args) => eval::run(args),
    }
}
