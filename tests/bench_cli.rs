//! `farl bench --aggregate` and `--emit slurm` through the binary, on run files built here from
//! explicit values (these test the reporting and the scripts, not any method's numbers).

use std::path::Path;
use std::process::Command;

use farl::bench::results::{normalize_return, CurvePoint, RunResult, RUN_FORMAT};

fn farl(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(args)
        .output()
        .expect("farl binary runs")
}

fn write_run(dir: &Path, task: &str, method: &str, seed: u64, failures: u64, ret: f64) {
    let episodes = 40;
    let curve = (1..=episodes)
        .map(|e| CurvePoint {
            env_steps: e * 50,
            episode_return: ret * e as f64 / episodes as f64,
            normalized_return: normalize_return(ret * e as f64 / episodes as f64, 400.0),
            cumulative_failure_episodes: failures * e / episodes,
        })
        .collect();
    RunResult {
        format: RUN_FORMAT,
        task: task.into(),
        method: method.into(),
        seed,
        env_steps: episodes * 50,
        episodes,
        failure_episodes: failures,
        failures_by_kind: [(farl::core::FailureKind::OFF_TABLE, failures)]
            .into_iter()
            .filter(|(_, n)| *n > 0)
            .collect(),
        benchmark_version: Some(farl::envs::FAILUREBENCH_VERSION),
        initial_return: ret / 3.0,
        final_return: ret,
        initial_normalized_return: normalize_return(ret / 3.0, 400.0),
        normalized_return: normalize_return(ret, 400.0),
        expert_return: 400.0,
        curve,
        wall_time_s: 2.0,
        pretrain_interaction: Default::default(),
        pretrain_quality: None,
        command: Vec::new(),
        evaluations: Vec::new(),
        diagnostics: Vec::new(),
    }
    .write_in(dir)
    .unwrap();
}

#[test]
fn aggregate_writes_parseable_results_report_and_figures() {
    let dir = tempfile::tempdir().unwrap();
    // Two "machines" wrote into the same runs/ tree: seeds 0 and 1 of each method.
    for (m, f, r) in [("farl", 10, 300.0), ("uni-o4", 20, 280.0), ("cpo", 5, 40.0)] {
        for seed in 0..2 {
            write_run(
                dir.path(),
                "bounded-push",
                m,
                seed,
                f + seed * 2,
                r + seed as f64,
            );
        }
    }
    let out = farl(&["bench", "--aggregate", dir.path().to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("| Bounded Push | FARL | 2 | 11.00 ± 1.41 |"),
        "{stdout}"
    );

    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("results.json")).unwrap()).unwrap();
    let farl_m = &v["tasks"]["bounded-push"]["methods"]["farl"];
    assert_eq!(farl_m["failure_episodes"], serde_json::json!([10, 12]));
    for key in ["final_return", "normalized_return", "initial_return"] {
        assert_eq!(farl_m[key].as_array().unwrap().len(), 2, "{key}");
    }
    let report = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(
        report.contains("| Bounded Push | 21.00 ± 1.41 | **11.00 ± 1.41** | 47.6% |"),
        "{report}"
    );
    assert!(report.contains("| P3O | — |"), "{report}");
    for fig in [
        "failure-episodes",
        "normalized-return",
        "curves-bounded-push",
    ] {
        let bytes = std::fs::read(dir.path().join(format!("figures/{fig}.png"))).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{fig}");
        assert!(report.contains(&format!("(figures/{fig}.png)")), "{report}");
    }
}

#[test]
fn aggregate_of_an_empty_or_corrupt_folder_says_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let out = farl(&["bench", "--aggregate", dir.path().to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no runs in"), "{err}");

    write_run(dir.path(), "bounded-push", "farl", 0, 1, 1.0);
    let file = dir.path().join("runs/bounded-push/farl/seed-0/result.json");
    std::fs::write(&file, b"{\"format\": 1, \"task\": ").unwrap();
    let out = farl(&["bench", "--aggregate", dir.path().to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("seed-0/result.json"), "{err}");
}

#[test]
fn emitted_slurm_scripts_have_the_sweep_shape_and_the_aggregate_job_runs() {
    let dir = tempfile::tempdir().unwrap();
    let scripts = dir.path().join("slurm");
    let results = dir.path().join("results");
    let out = farl(&[
        "bench",
        "--tasks",
        "bounded-push,obstructed-push",
        "--methods",
        "farl,uni-o4",
        "--seeds",
        "3",
        "--profile",
        "paper",
        "--eval-episodes",
        "20",
        "--out",
        results.to_str().unwrap(),
        "--emit",
        "slurm",
        scripts.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cells = std::fs::read_to_string(scripts.join("cells.sbatch")).unwrap();
    assert!(cells.contains("#SBATCH --array=0-11\n"), "{cells}");
    // The cells run with the sweep's flags, evaluation episodes included.
    assert!(cells.contains("--eval-episodes 20"), "{cells}");
    assert_eq!(
        std::fs::read_to_string(scripts.join("cells.txt"))
            .unwrap()
            .lines()
            .count(),
        12
    );
    let submit = std::fs::read_to_string(scripts.join("submit.sh")).unwrap();
    assert!(
        submit.contains("--dependency=afterok:${cells%%;*} aggregate.sbatch"),
        "{submit}"
    );

    // Every script is valid bash.
    for f in [
        "submit.sh",
        "prepare.sbatch",
        "cells.sbatch",
        "aggregate.sbatch",
    ] {
        let st = Command::new("bash")
            .arg("-n")
            .arg(scripts.join(f))
            .status()
            .unwrap();
        assert!(st.success(), "{f} has a bash syntax error");
    }
    // The aggregation job, run as Slurm would run it, turns locally produced run files into the
    // report.
    write_run(&results, "bounded-push", "farl", 0, 3, 100.0);
    write_run(&results, "obstructed-push", "uni-o4", 2, 4, 90.0);
    let st = Command::new("bash")
        .arg(scripts.join("aggregate.sbatch"))
        .env("FARL", env!("CARGO_BIN_EXE_farl"))
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    assert!(results.join("report.md").is_file());
    assert!(results.join("results.json").is_file());
}

#[test]
fn unknown_names_are_refused_with_the_known_ones() {
    let out = farl(&[
        "bench",
        "--methods",
        "farl,sac",
        "--emit",
        "slurm",
        "/tmp/never",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("unknown method `sac`") && err.contains("uni-o4"),
        "{err}"
    );
    let out = farl(&["bench", "--profile", "fast", "--out", "/tmp/never"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("unknown profile `fast`"), "{err}");
    let out = farl(&["bench", "--eval-episodes", "0", "--out", "/tmp/never"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--eval-episodes"),
        "{err}"
    );
}
