//! `farl bench`: the paper's experiments. Three modes:
//! - `farl bench --aggregate DIR`: merge every run file below `DIR/runs` (from this machine or
//!   copied from many) into `results.json`, `report.md` and the figures;
//! - `farl bench ... --emit slurm SCRIPTS`: write a Slurm job-array sweep of the same cells;
//! - `farl bench ... --out DIR`: run the pipeline here (collect → pretrain → fine-tune → evaluate).

use std::path::{Path, PathBuf};

use crate::bench::stages::FailureBenchStages;
use crate::bench::{self, pipeline, report, slurm, Profile, ProfileSettings, Stages};
use anyhow::{bail, Context};
use clap::Args;

use super::args::{count, count_u64};

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Tasks, comma-separated (default: the four FailureBench tasks).
    #[arg(long, value_delimiter = ',')]
    tasks: Vec<String>,
    /// Methods, comma-separated (default: every method this build can fine-tune).
    #[arg(long, value_delimiter = ',')]
    methods: Vec<String>,
    /// Seeds per method, seed indices 0..N (default: 2 for quick, 3 for paper).
    #[arg(long, value_parser = count_u64)]
    seeds: Option<u64>,
    /// Run only this seed index (one cell of a sweep; used by the Slurm scripts).
    #[arg(long, conflicts_with = "seeds")]
    seed_index: Option<u64>,
    /// Online fine-tuning env steps per run (default: the profile's).
    #[arg(long, value_parser = count_u64)]
    steps: Option<u64>,
    /// Evaluation episodes of the policy before and after each fine-tuning run, and of each
    /// periodic evaluation (default: the profile's, 50).
    #[arg(long, value_parser = count)]
    eval_episodes: Option<usize>,
    /// Evaluate the policy's mean action every N online steps of each run, for the report's
    /// learning curves (default: the profile's, never for quick, 100000 for paper; 0: never).
    #[arg(long)]
    eval_every: Option<u64>,
    /// Budget preset: `quick` (minutes) or `paper` (10^6 steps, three seeds).
    #[arg(long, default_value = "quick")]
    profile: String,
    /// Jobs at once (default: the number of CPUs, at most 2).
    #[arg(long, value_parser = count)]
    jobs: Option<usize>,
    /// Part of the work: `all`, `prepare` (demos and pre-training only) or `cells` (fine-tuning
    /// cells and what they still need; no report).
    #[arg(long, default_value = "all")]
    only: String,
    /// Results folder.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write cluster scripts instead of running: `--emit slurm SCRIPTS_DIR`.
    #[arg(long, num_args = 2, value_names = ["KIND", "DIR"])]
    emit: Vec<String>,
    /// Merge the run files below DIR/runs into DIR/results.json, DIR/report.md and DIR/figures.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["emit", "out"])]
    aggregate: Option<PathBuf>,
    /// Print results.json instead of the table (with --aggregate).
    #[arg(long)]
    json: bool,
}

/// The sweep the flags describe.
struct Sweep {
    tasks: Vec<String>,
    methods: Vec<String>,
    seeds: Vec<u64>,
    profile: Profile,
    settings: ProfileSettings,
}

fn check_names(what: &'static str, given: &[String], known: &[(&str, &str)]) -> anyhow::Result<()> {
    for name in given {
        if !known.iter().any(|(n, _)| n == name) {
            return Err(bench::BenchError::Unknown {
                what,
                name: name.clone(),
                known: known.iter().map(|(n, _)| n.to_string()).collect(),
            }
            .into());
        }
    }
    Ok(())
}

fn sweep(args: &BenchArgs) -> anyhow::Result<Sweep> {
    let profile: Profile = args.profile.parse()?;
    let mut settings = ProfileSettings::preset(profile);
    if let Some(steps) = args.steps {
        settings.steps = steps;
    }
    if let Some(n) = args.eval_episodes {
        anyhow::ensure!(n > 0, "--eval-episodes must be at least 1");
        settings.eval_episodes = n;
    }
    if let Some(n) = args.eval_every {
        settings.eval_every = n;
    }
    let or_all = |given: &[String], all: &[(&str, &str)]| -> Vec<String> {
        if given.is_empty() {
            all.iter().map(|(n, _)| n.to_string()).collect()
        } else {
            given.to_vec()
        }
    };
    let tasks = or_all(&args.tasks, bench::TASKS);
    check_names("task", &tasks, bench::TASKS)?;
    let methods = select_methods(&args.methods, available_methods())?;
    let seeds = match (args.seed_index, args.seeds) {
        (Some(k), _) => vec![k],
        (None, Some(0)) => bail!("--seeds must be at least 1"),
        (None, Some(n)) => (0..n).collect(),
        (None, None) => (0..ProfileSettings::default_seeds(profile)).collect(),
    };
    Ok(Sweep {
        tasks,
        methods,
        seeds,
        profile,
        settings,
    })
}

fn absolute(p: &Path) -> anyhow::Result<PathBuf> {
    Ok(if p.is_absolute() {
        p.to_path_buf()
    } else {
        std::env::current_dir()?.join(p)
    })
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    if let Some(dir) = &args.aggregate {
        return aggregate(dir, args.json);
    }
    let sw = sweep(&args)?;
    if !args.emit.is_empty() {
        let (kind, dir) = (&args.emit[0], PathBuf::from(&args.emit[1]));
        if kind != "slurm" {
            bail!("unknown --emit kind `{kind}`; known: slurm");
        }
        let scripts = absolute(&dir)?;
        let out = absolute(args.out.as_deref().unwrap_or(&dir))?;
        let spec = slurm::SlurmSweep {
            tasks: sw.tasks,
            methods: sw.methods,
            seeds: sw.seeds,
            profile: args.profile.clone(),
            steps: sw.settings.steps,
            eval_episodes: sw.settings.eval_episodes,
            eval_every: sw.settings.eval_every,
            out,
            farl: std::env::current_exe().context("locating the farl binary")?,
            cell_time: match sw.profile {
                Profile::Quick => "01:00:00".into(),
                Profile::Paper => "48:00:00".into(),
            },
            prepare_time: match sw.profile {
                Profile::Quick => "01:00:00".into(),
                Profile::Paper => "12:00:00".into(),
            },
        };
        let files = slurm::emit(&spec, &scripts)?;
        println!(
            "wrote {} files to {} ({} cells); submit with: bash {}",
            files.len(),
            scripts.display(),
            slurm::cell_count(&spec),
            scripts.join("submit.sh").display()
        );
        return Ok(());
    }
    let Some(out) = &args.out else {
        bail!("farl bench needs --out DIR (or --aggregate DIR, or --emit slurm DIR)");
    };
    let only = match args.only.as_str() {
        "all" => pipeline::Only::All,
        "prepare" => pipeline::Only::Prepare,
        "cells" => pipeline::Only::Cells,
        other => bail!("unknown --only `{other}`; known: all, prepare, cells"),
    };
    let plan = pipeline::Plan {
        tasks: sw.tasks,
        methods: sw.methods,
        seeds: sw.seeds,
        settings: sw.settings,
        jobs: args.jobs.unwrap_or_else(default_jobs),
        only,
    };
    run_pipeline(out, &plan, args.json)
}

/// Runs the pipeline into `out` and prints the comparison table (or `results.json`).
pub fn run_pipeline(out: &Path, plan: &pipeline::Plan, json: bool) -> anyhow::Result<()> {
    // Jobs run side by side, and each hands its parallel work (ensemble members, the halves of a
    // world-model batch) to rayon's one pool, one thread per core: a job waiting on the pool
    // does not run, so the cores stay as busy as the jobs and the pool together can keep them.
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let t0 = std::time::Instant::now();
    let summary = pipeline::run(out, plan, &bench::stages::FailureBenchStages, !json)?;
    let secs = t0.elapsed().as_secs_f64();
    if plan.only != pipeline::Only::All {
        println!(
            "{} jobs run, {} already done, in {secs:.0}s ({})",
            summary.ran.len(),
            summary.skipped.len(),
            out.display()
        );
        return Ok(());
    }
    let text = std::fs::read_to_string(out.join(bench::results::RESULTS_FILE))?;
    let res = bench::Results::from_json(&text, &out.join(bench::results::RESULTS_FILE))?;
    if json {
        println!("{}", res.to_json());
    } else {
        print!("{}", report::comparison_table(&res));
        println!(
            "\n{} jobs run, {} already done, in {secs:.0}s; report: {}",
            summary.ran.len(),
            summary.skipped.len(),
            out.join(report::REPORT_FILE).display()
        );
    }
    Ok(())
}

/// `given` checked against the methods this build can fine-tune, or `default` when empty.
pub fn select_methods(given: &[String], default: Vec<String>) -> anyhow::Result<Vec<String>> {
    let available = available_methods();
    for m in given {
        if !available.contains(m) {
            return Err(bench::BenchError::Unknown {
                what: "method",
                name: m.clone(),
                known: available,
            }
            .into());
        }
    }
    Ok(if given.is_empty() {
        default
    } else {
        given.to_vec()
    })
}

/// The methods the stage table can fine-tune (farl-algos' method table), in the paper's order.
pub fn available_methods() -> Vec<String> {
    let mut available: Vec<String> = FailureBenchStages.methods();
    available.sort_by_key(|m| {
        bench::METHODS
            .iter()
            .position(|(n, _)| n == m)
            .unwrap_or(usize::MAX)
    });
    available
}

/// Jobs at once by default.
pub fn default_jobs() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(2)
}

fn aggregate(dir: &Path, json: bool) -> anyhow::Result<()> {
    let (res, files) =
        bench::write_report(dir).with_context(|| format!("aggregating {}", dir.display()))?;
    if json {
        println!("{}", res.to_json());
    } else {
        print!("{}", report::comparison_table(&res));
        println!(
            "\nwrote {}, {} and {} figure(s) in {}",
            files.results.display(),
            files.report.display(),
            files.figures.len(),
            dir.join(bench::plots::FIGURES_DIR).display()
        );
    }
    if let Some(e) = files.figure_error {
        eprintln!("warning: figures not written: {e}");
    }
    Ok(())
}
