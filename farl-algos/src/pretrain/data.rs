//! The offline phase's data: the demonstration folder, checked against the task, split by kind,
//! and failure episodes split into a training and a held-out part.

use std::path::{Path, PathBuf};

use farl_core::{Dataset, DemoKind, Error, ObsNormalizer, Result};

/// Loads every `*.mcap` dataset in `dir` (sorted by name) into one dataset, refusing any file
/// recorded for another task than `task`, or, for a FailureBench task, under another FailureBench
/// version ([`farl_envs::check_version`]; a file without one is version 1).
pub fn load_data_dir(dir: &Path, task: &str) -> Result<Dataset> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    let mut all: Option<Dataset> = None;
    for f in &files {
        let d = Dataset::load_mcap(f)?;
        if d.task() != task {
            return Err(Error::Config {
                context: f.display().to_string(),
                message: format!("the dataset is for `{}`, not `{task}`", d.task()),
            });
        }
        farl_envs::check_version(
            task,
            d.benchmark_version(),
            f,
            "re-collect with `farl collect`",
        )?;
        match all.as_mut() {
            None => all = Some(d),
            Some(a) => a.extend_from(&d)?,
        }
    }
    all.ok_or_else(|| Error::Config {
        context: dir.display().to_string(),
        message: "no .mcap datasets in the data folder (run `farl collect` first)".into(),
    })
}

/// The task and recovery demos of a data folder, with their observation statistics.
pub struct Demos {
    /// Task demonstrations.
    pub task: Dataset,
    /// Recovery demonstrations that avoided the failure (all of them if none did).
    pub recovery: Dataset,
    /// Recovery episodes in the folder, before dropping the failed ones.
    pub recovery_episodes: usize,
    /// Failure demonstrations of the folder (often none: then they are collected).
    pub failure: Dataset,
    /// Observation statistics of task and recovery demos.
    pub normalizer: ObsNormalizer,
}

impl Demos {
    /// Splits `all` by kind; task and recovery demos are required.
    pub fn split(all: &Dataset, origin: &Path) -> Result<Self> {
        let task = all.filter_kind(DemoKind::Task);
        let rec_all = all.filter_kind(DemoKind::Recovery);
        // Clone only the recoveries that avoided the failure: BC on the failed ones would teach
        // π_rec to fail too.
        let recovery = without_failed_episodes(&rec_all)?;
        if task.is_empty() || recovery.is_empty() {
            return Err(Error::Config {
                context: origin.display().to_string(),
                message: format!(
                    "needs task and recovery demos (found {} task, {} recovery transitions)",
                    task.len(),
                    recovery.len()
                ),
            });
        }
        let mut norm_data = task.clone();
        norm_data.extend_from(&recovery)?;
        Ok(Self {
            normalizer: norm_data.obs_normalizer(),
            recovery_episodes: rec_all.episodes().len(),
            failure: all.filter_kind(DemoKind::Failure),
            task,
            recovery,
        })
    }
}

/// The episodes of `data` without a cost-1 step (all of `data` if every episode has one).
fn without_failed_episodes(data: &Dataset) -> Result<Dataset> {
    let mut out = Dataset::new(data.task(), data.obs_dim(), data.act_dim());
    for ep in data.episodes().iter().filter(|e| !e.has_failure()) {
        for i in ep.range.clone() {
            out.push(data.get(i))?;
        }
    }
    Ok(if out.is_empty() { data.clone() } else { out })
}

/// Splits episodes of `data` into (train, held-out) with every k-th episode held out,
/// k = round(1 / `heldout_fraction`) (`heldout_fraction` in (0, 0.5]).
pub fn split_episodes(data: &Dataset, heldout_fraction: f32) -> Result<(Dataset, Dataset)> {
    if !(heldout_fraction > 0.0 && heldout_fraction <= 0.5) {
        return Err(Error::Config {
            context: "held-out split".into(),
            message: format!("heldout_fraction must be in (0, 0.5], got {heldout_fraction}"),
        });
    }
    let k = (1.0 / heldout_fraction).round() as usize;
    let mut train = Dataset::new(data.task(), data.obs_dim(), data.act_dim());
    let mut held = Dataset::new(data.task(), data.obs_dim(), data.act_dim());
    for (j, ep) in data.episodes().iter().enumerate() {
        let dst = if j % k == k - 1 {
            &mut held
        } else {
            &mut train
        };
        for i in ep.range.clone() {
            dst.push(data.get(i))?;
        }
    }
    Ok((train, held))
}

/// Refuses, before any training, failure demos from the data folder `origin` whose held-out
/// split ([`split_episodes`]) could not calibrate a critic: no held-out episode with a failure,
/// or no held-out safe step. Failure data collected by the pre-training itself is large enough.
pub fn check_heldout_split(failure: &Dataset, heldout_fraction: f32, origin: &Path) -> Result<()> {
    let (_, held) = split_episodes(failure, heldout_fraction)?;
    let episodes = held.episodes();
    let failing = episodes.iter().filter(|e| e.has_failure()).count();
    let safe_steps = held.costs().iter().filter(|&&c| c == 0.0).count();
    if failing > 0 && safe_steps > 0 {
        return Ok(());
    }
    Err(Error::Config {
        context: origin.display().to_string(),
        message: format!(
            "the critics are calibrated on every {}th failure-demo episode, and the folder's {} \
             failure-demo episodes leave {} held out with {failing} failures and {safe_steps} \
             safe steps; record more failure demos (at least {} episodes with failures)",
            (1.0 / heldout_fraction).round(),
            failure.episodes().len(),
            episodes.len(),
            (1.0 / heldout_fraction).round()
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_fifth_episode_is_held_out_and_bad_fractions_are_refused() {
        let data = crate::uni_o4::tests::reach_demos(10, 1);
        let (train, held) = split_episodes(&data, 0.2).unwrap();
        assert_eq!((train.episodes().len(), held.episodes().len()), (8, 2));
        assert_eq!(train.len() + held.len(), data.len());
        for bad in [0.0, -0.1, 0.6, f32::NAN] {
            let err = split_episodes(&data, bad).unwrap_err().to_string();
            assert!(err.contains("heldout_fraction"), "{err}");
        }
    }

    /// `n` three-step episodes; those whose index is in `failing` end in a failure.
    fn failure_demos(n: u32, failing: &[u32]) -> Dataset {
        let mut d = Dataset::new("toy", 1, 1);
        for episode in 0..n {
            for step in 0..3 {
                let fails = step == 2 && failing.contains(&episode);
                d.push(farl_core::TransitionRef {
                    obs: &[step as f32],
                    action: &[0.0],
                    reward: 0.0,
                    cost: fails as u8 as f32,
                    next_obs: &[step as f32 + 1.0],
                    terminated: fails,
                    truncated: step == 2 && !fails,
                    episode,
                    kind: DemoKind::Failure,
                })
                .unwrap();
            }
        }
        d
    }

    #[test]
    fn failure_demos_too_few_to_hold_out_a_failure_are_refused_before_training() {
        let origin = Path::new("data");
        check_heldout_split(&failure_demos(5, &[4]), 0.2, origin).unwrap();
        for (n, failing) in [(4, &[0, 1, 2, 3][..]), (5, &[0, 1, 2, 3][..]), (10, &[])] {
            let err = check_heldout_split(&failure_demos(n, failing), 0.2, origin)
                .unwrap_err()
                .to_string();
            assert!(err.contains("record more failure demos"), "{n}: {err}");
            assert!(err.starts_with("invalid config for data"), "{err}");
        }
    }

    #[test]
    fn a_dataset_of_another_failurebench_version_is_refused_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let toy = crate::uni_o4::tests::reach_demos(2, 1);
        let mut mine = Dataset::new("bounded-push", toy.obs_dim(), toy.act_dim())
            .with_benchmark_version(Some(farl_envs::FAILUREBENCH_VERSION));
        mine.extend_from(&toy).unwrap();
        mine.save_mcap(dir.path().join("a.mcap")).unwrap();
        load_data_dir(dir.path(), "bounded-push").unwrap();
        // Collected before versions: no version in its metadata, so version 1.
        mine.clone()
            .with_benchmark_version(None)
            .save_mcap(dir.path().join("b.mcap"))
            .unwrap();
        let err = load_data_dir(dir.path(), "bounded-push").unwrap_err();
        assert!(
            matches!(err, Error::BenchmarkVersion { found: 1, .. }),
            "{err}"
        );
        let msg = err.to_string();
        assert!(
            msg.ends_with(
                "b.mcap: FailureBench version 1, this build is version 2; re-collect with `farl collect`"
            ),
            "{msg}"
        );
        // A toy env's data carries no version and needs none.
        let toy_dir = tempfile::tempdir().unwrap();
        toy.save_mcap(toy_dir.path().join("t.mcap")).unwrap();
        load_data_dir(toy_dir.path(), toy.task()).unwrap();
    }

    #[test]
    fn a_file_of_another_task_is_refused_wherever_it_sorts() {
        let dir = tempfile::tempdir().unwrap();
        let mine = crate::uni_o4::tests::reach_demos(2, 1);
        mine.save_mcap(dir.path().join("a.mcap")).unwrap();
        let mut other = Dataset::new("other-task", mine.obs_dim(), mine.act_dim());
        other.extend_from(&mine).unwrap();
        other.save_mcap(dir.path().join("b.mcap")).unwrap();
        let err = load_data_dir(dir.path(), mine.task())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("b.mcap") && err.contains("other-task"),
            "{err}"
        );
    }
}
