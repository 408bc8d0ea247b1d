//! `farl run`: the main job of the README. `farl bench --profile quick` on one task with every method
//! this build can fine-tune but `mppi` (unless `--methods` names it), printing the comparison
//! table at the end.

use std::path::PathBuf;

use crate::bench::{pipeline, Profile, ProfileSettings};
use clap::Args;

use super::bench::{available_methods, default_jobs, run_pipeline, select_methods};

/// Left out of the main job by default: MPPI plans 512 world-model sequences of 10 steps, 6 times,
/// for every shielded env at every step, so its cells take several times longer than all the
/// others together (docs/notes.md).
const SLOW_BY_DEFAULT: &[&str] = &["mppi"];

#[derive(Args, Debug)]
pub struct RunArgs {
    /// Task.
    #[arg(long, default_value = "bounded-push")]
    task: String,
    /// Results folder (resumable: run again to continue a killed run).
    #[arg(long, default_value = "farl-results/run")]
    out: PathBuf,
    /// Methods, comma-separated (default: every method but `mppi`, the slowest by far).
    #[arg(long, value_delimiter = ',')]
    methods: Vec<String>,
    /// Jobs at once (default: the number of CPUs, at most 2).
    #[arg(long, value_parser = super::args::count)]
    jobs: Option<usize>,
    /// Print results.json instead of the table.
    #[arg(long)]
    json: bool,
}

pub fn run(args: RunArgs) -> anyhow::Result<()> {
    if !crate::bench::TASKS.iter().any(|(t, _)| *t == args.task) {
        return Err(crate::bench::BenchError::Unknown {
            what: "task",
            name: args.task,
            known: crate::bench::TASKS
                .iter()
                .map(|(t, _)| t.to_string())
                .collect(),
        }
        .into());
    }
    let plan = pipeline::Plan {
        tasks: vec![args.task],
        methods: select_methods(
            &args.methods,
            available_methods()
                .into_iter()
                .filter(|m| !SLOW_BY_DEFAULT.contains(&m.as_str()))
                .collect(),
        )?,
        seeds: (0..ProfileSettings::default_seeds(Profile::Quick)).collect(),
        settings: ProfileSettings::preset(Profile::Quick),
        jobs: args.jobs.unwrap_or_else(default_jobs),
        only: pipeline::Only::All,
    };
    run_pipeline(&args.out, &plan, args.json)
}
