//! [`FAILUREBENCH_VERSION`]: the version of the benchmark's rules and demonstrations, recorded in
//! every artifact of a FailureBench task (datasets, pre-training manifests, bench run files) and
//! checked by every consumer ([`check_version`]), since numbers of two versions are not
//! comparable. Versions (docs/failurebench.md, "Versions"):
//!
//! - 1: everything before versions were recorded (an artifact without a version is version 1);
//! - 2: the object leaving the table is a failure (`off_table`) in every task, failures carry a
//!   kind, and the task demos come from the scripted medium policy.

use std::path::Path;

use crate::tasks::Task;

/// The FailureBench version this build implements.
pub const FAILUREBENCH_VERSION: u32 = 2;

/// The version of an artifact that records none.
pub const UNVERSIONED: u32 = 1;

/// The benchmark's name in version errors.
pub const BENCHMARK: &str = "FailureBench";

/// The version an artifact of `task` records: [`FAILUREBENCH_VERSION`] for a registered
/// FailureBench task, `None` for any other env (a robot, a toy env), whose artifacts carry none.
pub fn version_for(task: &str) -> Option<u32> {
    Task::from_name(task)
        .is_ok()
        .then_some(FAILUREBENCH_VERSION)
}

/// Refuses an artifact of FailureBench task `task` at `path` that records version `found`
/// (`None`: [`UNVERSIONED`]) other than [`FAILUREBENCH_VERSION`], with a
/// [`farl_core::Error::BenchmarkVersion`] that names the file, both versions and `remedy` (what
/// to do instead, e.g. "re-collect with `farl collect`"). Artifacts of other envs pass.
pub fn check_version(
    task: &str,
    found: Option<u32>,
    path: &Path,
    remedy: &str,
) -> farl_core::Result<()> {
    if version_for(task).is_none() {
        return Ok(());
    }
    let found = found.unwrap_or(UNVERSIONED);
    if found == FAILUREBENCH_VERSION {
        return Ok(());
    }
    Err(farl_core::Error::BenchmarkVersion {
        path: path.to_path_buf(),
        benchmark: BENCHMARK.to_string(),
        found,
        expected: FAILUREBENCH_VERSION,
        remedy: remedy.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn other_versions_of_failurebench_tasks_are_refused_with_what_to_do() {
        let p = Path::new("data/bounded-push/task.mcap");
        let remedy = "re-collect with `farl collect`";
        check_version("bounded-push", Some(FAILUREBENCH_VERSION), p, remedy).unwrap();
        let err = check_version("bounded-push", None, p, remedy).unwrap_err();
        assert!(matches!(
            err,
            farl_core::Error::BenchmarkVersion {
                found: 1,
                expected: 2,
                ..
            }
        ));
        assert_eq!(
            err.to_string(),
            "data/bounded-push/task.mcap: FailureBench version 1, this build is version 2; \
             re-collect with `farl collect`"
        );
        let err = check_version("bounded-push", Some(3), p, remedy).unwrap_err();
        assert!(
            err.to_string()
                .contains("version 3, this build is version 2"),
            "{err}"
        );
        // Not a FailureBench task (a robot env, a toy env): no version to check.
        check_version("toy-reach", None, p, remedy).unwrap();
        assert_eq!(version_for("toy-reach"), None);
        assert_eq!(
            version_for("franka-bounded-soccer"),
            Some(FAILUREBENCH_VERSION)
        );
    }
}
