//! Value parsers the subcommands share, so a bad flag is refused by clap with the flag's name and
//! the allowed range before any work starts; and [`by_kind`], the failure-kind counts of their
//! summary lines.

/// A whole number ≥ 1 (steps, episodes, envs, jobs).
pub fn count(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// A whole number ≥ 1, as `u64`.
pub fn count_u64(s: &str) -> Result<u64, String> {
    count(s).map(|n| n as u64)
}

/// A finite number ≥ 0 (action noise, thresholds).
pub fn non_negative(s: &str) -> Result<f32, String> {
    let v: f32 = s
        .parse()
        .map_err(|e: std::num::ParseFloatError| e.to_string())?;
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(format!("must be a finite number ≥ 0, got {v}"))
    }
}

/// The longest run a duration flag accepts, in seconds (a day).
pub const MAX_SECONDS: f64 = 86_400.0;

/// A duration in seconds: finite, > 0 and at most [`MAX_SECONDS`].
pub fn seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|e: std::num::ParseFloatError| e.to_string())?;
    if v.is_finite() && v > 0.0 && v <= MAX_SECONDS {
        Ok(v)
    } else {
        Err(format!("must be in (0, {MAX_SECONDS}] seconds, got {v}"))
    }
}

/// A probability in [0, 1].
pub fn probability(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|e: std::num::ParseFloatError| e.to_string())?;
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("must be in [0, 1], got {v}"))
    }
}

/// Checks before any work that `path` can take an output file with extension `ext`: not a
/// folder, the right extension, its folder creatable (created now).
pub fn output_file(path: &std::path::Path, ext: &str) -> anyhow::Result<()> {
    anyhow::ensure!(
        !path.is_dir(),
        "{} is a folder; give a file name ending in .{ext}",
        path.display()
    );
    anyhow::ensure!(
        path.extension().is_some_and(|e| e == ext),
        "{} must end in .{ext} (that is the format written)",
        path.display()
    );
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow::anyhow!("cannot create the folder of {}: {e}", path.display()))?;
    }
    Ok(())
}

/// Checks before any work that `path` can be an output folder (creating it now).
pub fn output_dir(path: &std::path::Path) -> anyhow::Result<()> {
    anyhow::ensure!(
        !path.is_file(),
        "{} is a file; give a folder for the outputs",
        path.display()
    );
    std::fs::create_dir_all(path)
        .map_err(|e| anyhow::anyhow!("cannot create the output folder {}: {e}", path.display()))
}

/// ` (boundary 3, off_table 1)`: failure episodes by kind for a summary line; empty without any.
pub fn by_kind(counts: &std::collections::BTreeMap<farl_core::FailureKind, usize>) -> String {
    if counts.is_empty() {
        return String::new();
    }
    let parts: Vec<String> = counts.iter().map(|(k, n)| format!("{k} {n}")).collect();
    format!(" ({})", parts.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parsers_refuse_what_would_run_wrong() {
        assert_eq!(count("3"), Ok(3));
        assert!(count("0").unwrap_err().contains("at least 1"));
        assert!(count("-1").is_err());
        assert_eq!(non_negative("0.5"), Ok(0.5));
        for bad in ["nan", "inf", "-0.1"] {
            assert!(
                non_negative(bad).unwrap_err().contains("finite number ≥ 0"),
                "{bad}"
            );
        }
        assert_eq!(seconds("2.5"), Ok(2.5));
        for bad in ["inf", "nan", "0", "-1", "1e9"] {
            assert!(seconds(bad).is_err(), "{bad}");
        }
        assert_eq!(probability("1"), Ok(1.0));
        assert!(probability("nan").is_err() && probability("1.5").is_err());
    }

    #[test]
    fn outputs_are_checked_before_the_work() {
        let dir = tempfile::tempdir().unwrap();
        let err = |r: anyhow::Result<()>| r.unwrap_err().to_string();
        assert!(err(output_file(dir.path(), "mcap")).contains("is a folder"));
        assert!(err(output_file(&dir.path().join("x.jpg"), "png")).contains("must end in .png"));
        output_file(&dir.path().join("new/sub/x.png"), "png").unwrap();
        assert!(dir.path().join("new/sub").is_dir());
        let file = dir.path().join("f.txt");
        std::fs::write(&file, "x").unwrap();
        assert!(err(output_dir(&file)).contains("is a file"));
        assert!(err(output_file(&file.join("x.mcap"), "mcap")).contains("cannot create"));
        output_dir(&dir.path().join("runs/a")).unwrap();
    }
}
