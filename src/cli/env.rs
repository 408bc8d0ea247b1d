//! `farl env bench|rollout|render`: FailureBench throughput, policy evaluation, and
//! a top-down picture of an episode.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use farl_envs::{bench, reference, render, rollout, scripted, FailureBench, Task, TaskConfig};

#[derive(Args, Debug)]
pub struct EnvArgs {
    #[command(subcommand)]
    command: EnvCommand,
}

#[derive(Subcommand, Debug)]
enum EnvCommand {
    /// Physics throughput: control steps per second on one thread.
    Bench {
        /// Task name (see `farl list`).
        #[arg(long)]
        task: String,
        /// Control steps to run.
        #[arg(long, default_value_t = 100_000, value_parser = super::args::count)]
        steps: usize,
        /// Seed of the episodes and noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print `{"task","steps","steps_per_sec"}`.
        #[arg(long)]
        json: bool,
    },
    /// Evaluates a scripted policy: success rate, failure episodes, returns.
    Rollout {
        /// Task name.
        #[arg(long)]
        task: String,
        /// expert, recovery, careless (pushes straight at the goal) or random.
        #[arg(long, default_value = "expert")]
        policy: String,
        /// Standard deviation of Gaussian action noise.
        #[arg(long, default_value_t = 0.0, value_parser = super::args::non_negative)]
        noise: f32,
        /// Episodes to run.
        #[arg(long, default_value_t = 100, value_parser = super::args::count)]
        episodes: usize,
        /// Base seed (episode i uses a seed derived from it).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Draws the scene and one episode's hand and object paths, top-down, as a PNG.
    Render {
        /// Task name.
        #[arg(long)]
        task: String,
        /// expert, recovery, careless (pushes straight at the goal) or random.
        #[arg(long, default_value = "expert")]
        policy: String,
        /// Episode seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Standard deviation of Gaussian action noise.
        #[arg(long, default_value_t = 0.0, value_parser = super::args::non_negative)]
        noise: f32,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn run(args: EnvArgs) -> anyhow::Result<()> {
    match args.command {
        EnvCommand::Bench {
            task,
            steps,
            seed,
            json,
        } => {
            let task = Task::from_name(&task)?;
            let r = bench::bench(task, steps, seed)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "{}: {} steps, {:.0} steps/s (one thread)",
                    r.task, r.steps, r.steps_per_sec
                );
            }
        }
        EnvCommand::Rollout {
            task,
            policy,
            noise,
            episodes,
            seed,
            json,
        } => {
            let t = Task::from_name(&task)?;
            anyhow::ensure!(
                noise.is_finite() && noise >= 0.0,
                "--noise must be a finite number >= 0, got {noise}"
            );
            let p = scripted::by_name(t, &policy)?;
            let mut env = FailureBench::new(t, TaskConfig::default());
            let s = rollout::evaluate(&mut env, p.as_ref(), noise, episodes, seed)?;
            let normalized = reference::normalized_return(t, s.mean_return);
            let out = serde_json::json!({
                "task": t.name(),
                "policy": policy,
                "episodes": s.episodes,
                "success_rate": s.success_rate,
                "failure_episodes": s.failure_episodes,
                "failures_by_kind": s.failures_by_kind,
                "mean_return": s.mean_return,
                "normalized_return": normalized,
            });
            if json {
                println!("{out}");
            } else {
                println!(
                    "{} / {policy} (noise {noise}): {} episodes, success {:.2}, failure episodes {}{}, mean return {:.1} (normalised {:.1})",
                    t.name(), s.episodes, s.success_rate, s.failure_episodes,
                    super::args::by_kind(&s.failures_by_kind), s.mean_return, normalized
                );
            }
        }
        EnvCommand::Render {
            task,
            policy,
            seed,
            noise,
            out,
        } => {
            let t = Task::from_name(&task)?;
            super::args::output_file(&out, "png")?;
            let p = scripted::by_name(t, &policy)?;
            let trace = render::trace_episode(t, p.as_ref(), noise, seed)?;
            render::draw(t, &trace, &out)
                .with_context(|| format!("rendering {}", out.display()))?;
            let o = trace.outcome;
            println!(
                "wrote {} ({} steps, success {}, failure {}, return {:.1})",
                out.display(),
                o.length,
                o.success,
                o.failure,
                o.ret
            );
        }
    }
    Ok(())
}
