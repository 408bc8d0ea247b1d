//! `farl bench ... --emit slurm DIR`: the same sweep as a Slurm job array, for running beyond one
//! machine.
//!
//! Three jobs, chained by `submit.sh` with `--dependency=afterok`:
//! 1. `prepare.sbatch`, an array with one task per bench task (collect demos, pre-train), so cells
//!    never race to prepare the same task on a shared file system;
//! 2. `cells.sbatch`, an array with one task per task × method × seed (line `i + 1` of
//!    `cells.txt`), each running a single `farl bench --only cells` cell that writes its run file;
//! 3. `aggregate.sbatch`, one job running `farl bench --aggregate OUT` once every cell succeeded.
//!
//! All paths in the scripts are absolute, and the results folder must be on a file system every
//! node sees (or copy each node's `runs/` tree into one folder and aggregate there).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::BenchError;

/// A sweep to emit.
#[derive(Clone, Debug)]
pub struct SlurmSweep {
    /// Tasks.
    pub tasks: Vec<String>,
    /// Methods.
    pub methods: Vec<String>,
    /// Seed indices.
    pub seeds: Vec<u64>,
    /// `quick` or `paper`.
    pub profile: String,
    /// Fine-tuning steps per run.
    pub steps: u64,
    /// Evaluation episodes before and after each run.
    pub eval_episodes: usize,
    /// Periodic evaluations every this many steps (0: none).
    pub eval_every: u64,
    /// Results folder (absolute).
    pub out: PathBuf,
    /// The `farl` binary the jobs run (absolute; `$FARL` overrides it at submit time).
    pub farl: PathBuf,
    /// `#SBATCH --time` of one cell, `HH:MM:SS`.
    pub cell_time: String,
    /// `#SBATCH --time` of one task's preparation.
    pub prepare_time: String,
}

/// The files written, by name.
pub const SLURM_FILES: &[&str] = &[
    "submit.sh",
    "prepare.sbatch",
    "cells.sbatch",
    "aggregate.sbatch",
    "tasks.txt",
    "cells.txt",
];

/// Quotes a string for bash (single quotes, with embedded quotes escaped).
fn sh(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn header(s: &mut String, job: &str, sweep: &SlurmSweep, log_dir: &Path, time: &str) {
    let _ = writeln!(s, "#!/bin/bash");
    let _ = writeln!(s, "#SBATCH --job-name={job}");
    let _ = writeln!(s, "#SBATCH --cpus-per-task=2");
    let _ = writeln!(s, "#SBATCH --mem=8G");
    let _ = writeln!(s, "#SBATCH --time={time}");
    let _ = writeln!(s, "#SBATCH --output={}/%x-%A_%a.out", log_dir.display());
    let _ = writeln!(
        s,
        "# Emitted by `farl bench --emit slurm` (profile {}). Edit resources to suit your cluster.",
        sweep.profile
    );
    let _ = writeln!(s, "set -euo pipefail");
    let _ = writeln!(s, "FARL=\"${{FARL:-{}}}\"", sweep.farl.display());
    let _ = writeln!(s, "OUT={}", sh(&sweep.out.display().to_string()));
    let _ = writeln!(
        s,
        "SCRIPTS={}",
        sh(&log_dir.parent().unwrap_or(log_dir).display().to_string())
    );
    // rayon's pool takes the CPUs the task is given (its parallel work: ensemble members and
    // the halves of a world-model batch).
}

/// Number of cells (array tasks of `cells.sbatch`).
pub fn cell_count(sweep: &SlurmSweep) -> usize {
    sweep.tasks.len() * sweep.methods.len() * sweep.seeds.len()
}

/// Writes the scripts into `scripts_dir` and returns their paths.
pub fn emit(sweep: &SlurmSweep, scripts_dir: &Path) -> Result<Vec<PathBuf>, BenchError> {
    if cell_count(sweep) == 0 {
        return Err(BenchError::InvalidRun {
            origin: "--emit slurm".into(),
            reason: "the sweep has no cells (no tasks, methods or seeds)".into(),
        });
    }
    let log_dir = scripts_dir.join("logs");
    std::fs::create_dir_all(&log_dir).map_err(|e| farl_core::Error::io(&log_dir, e))?;
    let common = format!(
        "--out \"$OUT\" --profile {} --steps {} --eval-episodes {} --eval-every {} --jobs 1",
        sweep.profile, sweep.steps, sweep.eval_episodes, sweep.eval_every
    );

    let tasks_txt: String = sweep.tasks.iter().map(|t| format!("{t}\n")).collect();
    let mut cells_txt = String::new();
    for t in &sweep.tasks {
        for m in &sweep.methods {
            for k in &sweep.seeds {
                let _ = writeln!(cells_txt, "{t} {m} {k}");
            }
        }
    }

    let mut prepare = String::new();
    header(
        &mut prepare,
        "farl-prepare",
        sweep,
        &log_dir,
        &sweep.prepare_time,
    );
    let _ = writeln!(prepare, "#SBATCH --array=0-{}", sweep.tasks.len() - 1);
    let _ = writeln!(
        prepare,
        "TASK=$(sed -n \"$((SLURM_ARRAY_TASK_ID + 1))p\" \"$SCRIPTS/tasks.txt\")"
    );
    let _ = writeln!(
        prepare,
        "\"$FARL\" bench {common} --only prepare --tasks \"$TASK\" --methods {}",
        sweep.methods.join(",")
    );

    let mut cells = String::new();
    header(&mut cells, "farl-cell", sweep, &log_dir, &sweep.cell_time);
    let _ = writeln!(cells, "#SBATCH --array=0-{}", cell_count(sweep) - 1);
    let _ = writeln!(
        cells,
        "read -r TASK METHOD SEED < <(sed -n \"$((SLURM_ARRAY_TASK_ID + 1))p\" \"$SCRIPTS/cells.txt\")"
    );
    let _ = writeln!(
        cells,
        "\"$FARL\" bench {common} --only cells --tasks \"$TASK\" --methods \"$METHOD\" --seed-index \"$SEED\""
    );

    let mut aggregate = String::new();
    header(
        &mut aggregate,
        "farl-aggregate",
        sweep,
        &log_dir,
        "00:15:00",
    );
    let _ = writeln!(aggregate, "\"$FARL\" bench --aggregate \"$OUT\"");

    let mut submit = String::from("#!/bin/bash\n");
    let _ = writeln!(
        submit,
        "# Submits the sweep: {} task(s) x {} method(s) x {} seed(s) = {} cells, then the report.",
        sweep.tasks.len(),
        sweep.methods.len(),
        sweep.seeds.len(),
        cell_count(sweep)
    );
    submit.push_str("set -euo pipefail\ncd \"$(dirname \"$0\")\"\n");
    submit.push_str("prep=$(sbatch --parsable prepare.sbatch)\n");
    submit.push_str("cells=$(sbatch --parsable --dependency=afterok:${prep%%;*} cells.sbatch)\n");
    submit
        .push_str("agg=$(sbatch --parsable --dependency=afterok:${cells%%;*} aggregate.sbatch)\n");
    submit.push_str("echo \"submitted: prepare ${prep}, cells ${cells}, aggregate ${agg}\"\n");

    let files = [
        ("submit.sh", submit),
        ("prepare.sbatch", prepare),
        ("cells.sbatch", cells),
        ("aggregate.sbatch", aggregate),
        ("tasks.txt", tasks_txt),
        ("cells.txt", cells_txt),
    ];
    let mut out = Vec::new();
    for (name, text) in files {
        let path = scripts_dir.join(name);
        farl_core::io::write_atomic(&path, text.as_bytes())?;
        #[cfg(unix)]
        if name.ends_with(".sh") || name.ends_with(".sbatch") {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755))
                .map_err(|e| farl_core::Error::io(&path, e))?;
        }
        out.push(path);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sweep() -> SlurmSweep {
        SlurmSweep {
            tasks: vec!["bounded-push".into(), "bounded-soccer".into()],
            methods: vec!["farl".into(), "uni-o4".into(), "cpo".into()],
            seeds: vec![0, 1, 2],
            profile: "paper".into(),
            steps: 1_000_000,
            eval_episodes: 50,
            eval_every: 0,
            out: "/scratch/me/bench".into(),
            farl: "/opt/farl/bin/farl".into(),
            cell_time: "24:00:00".into(),
            prepare_time: "04:00:00".into(),
        }
    }

    #[test]
    fn array_sizes_and_dependencies() {
        let dir = tempfile::tempdir().unwrap();
        let files = emit(&sweep(), dir.path()).unwrap();
        assert_eq!(files.len(), SLURM_FILES.len());
        let read = |n: &str| std::fs::read_to_string(dir.path().join(n)).unwrap();
        let cells = read("cells.sbatch");
        assert!(cells.contains("#SBATCH --array=0-17\n"), "{cells}");
        assert!(cells.contains(
            "--only cells --tasks \"$TASK\" --methods \"$METHOD\" --seed-index \"$SEED\""
        ));
        assert!(cells.contains("--profile paper --steps 1000000 --eval-episodes 50"));
        let lines: Vec<String> = read("cells.txt").lines().map(String::from).collect();
        assert_eq!(lines.len(), 18);
        assert_eq!(lines[0], "bounded-push farl 0");
        assert_eq!(lines[17], "bounded-soccer cpo 2");
        let mut uniq = lines.clone();
        uniq.sort();
        uniq.dedup();
        assert_eq!(uniq.len(), 18);
        assert!(read("prepare.sbatch").contains("#SBATCH --array=0-1\n"));
        let submit = read("submit.sh");
        let p = submit.find("sbatch --parsable prepare.sbatch").unwrap();
        let c = submit
            .find("--dependency=afterok:${prep%%;*} cells.sbatch")
            .unwrap();
        let a = submit
            .find("--dependency=afterok:${cells%%;*} aggregate.sbatch")
            .unwrap();
        assert!(p < c && c < a, "{submit}");
        assert!(read("aggregate.sbatch").contains("bench --aggregate \"$OUT\""));
        assert!(read("aggregate.sbatch").contains("OUT='/scratch/me/bench'"));
    }

    #[test]
    fn empty_sweep_is_refused_and_quotes_survive() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = sweep();
        s.seeds.clear();
        assert!(emit(&s, dir.path()).is_err());
        assert_eq!(sh("it's"), r"'it'\''s'");
    }
}
