//! How FailureBench tasks are registered: [`register_task!`](crate::register_task) adds a
//! [`Task`] to this crate's task collection and makes it an env plugin of the workspace registry
//! under its name, with [`TaskConfig`] as its typed config. Registration works from any crate
//! (through `inventory`), so a task defined elsewhere is found by [`Task::from_name`] and built by
//! `farl_core::registry::build_env` like the built-in ones.

use farl_core::{Env, Result};

use crate::env::{FailureBench, TaskConfig};
use crate::error::EnvError;
use crate::tasks::Task;

/// A task in the collection (what [`register_task!`](crate::register_task) submits).
#[doc(hidden)]
pub struct TaskEntry(pub Task);

farl_core::inventory::collect!(TaskEntry);

/// Every registered task, sorted by name.
pub fn tasks() -> Vec<Task> {
    let mut v: Vec<Task> = farl_core::inventory::iter::<TaskEntry>
        .into_iter()
        .map(|e| e.0)
        .collect();
    v.sort_by_key(|t| t.name());
    v
}

/// The registered task named `name`.
pub fn find_task(name: &str) -> std::result::Result<Task, EnvError> {
    let mut found = farl_core::inventory::iter::<TaskEntry>
        .into_iter()
        .filter(|e| e.0.name() == name);
    match (found.next(), found.next()) {
        (Some(e), None) => Ok(e.0),
        (Some(_), Some(_)) => Err(EnvError::DuplicateTask(name.to_string())),
        (None, _) => Err(EnvError::UnknownTask {
            name: name.to_string(),
            available: tasks()
                .iter()
                .map(|t| t.name())
                .collect::<Vec<_>>()
                .join(", "),
        }),
    }
}

/// Builds `task` as a boxed env (the env plugin's build function).
pub fn build(task: Task, cfg: TaskConfig) -> Result<Box<dyn Env>> {
    cfg.validate(task.name())?;
    Ok(Box::new(FailureBench::new(task, cfg)))
}

/// Registers a FailureBench task: `register_task!(TASK)` where `TASK` is a `const`
/// [`Task`](crate::Task) (built with [`Task::new`](crate::Task::new)). The task is then found by
/// [`Task::from_name`](crate::Task::from_name), listed by `farl list`, and built by
/// `farl_core::registry::build_env` under its name with a [`TaskConfig`](crate::TaskConfig)
/// section. Works from any crate that depends on farl-envs (or the `farl` facade); call
/// `farl_envs::link()` (or `farl::link_all()`) in a binary that names nothing else of farl-envs.
///
/// ```
/// use farl_envs::scene::{Scene, SceneSpec};
/// use farl_envs::tasks::{Layout, PUCK, PUCK_FRICTION};
/// use farl_envs::{Task, TaskDef};
/// use rapier3d::prelude::Vector;
///
/// struct Still;
/// impl TaskDef for Still {
///     fn scene(&self) -> SceneSpec {
///         SceneSpec::new(PUCK, PUCK_FRICTION)
///     }
///     fn sample_layout(&self, _rng: &mut dyn rand::RngCore) -> Layout {
///         Layout::new(Vector::new(0.0, 0.65, 0.02), Vector::new(0.0, 0.85, 0.02), PUCK_FRICTION)
///     }
///     fn failure(&self, _scene: &Scene, _layout: &Layout) -> bool {
///         false
///     }
/// }
/// const STILL: Task = Task::new("still-push", "a puck that cannot fail", &Still);
/// farl_envs::register_task!(STILL);
///
/// # fn main() {
/// let env = farl_core::registry::build_env(
///     "still-push",
///     &Default::default(),
///     &farl_core::registry::BuildContext::default(),
/// )
/// .unwrap();
/// assert_eq!(env.spec().name, "still-push");
/// # }
/// ```
#[macro_export]
macro_rules! register_task {
    ($task:expr $(,)?) => {
        $crate::__private::farl_core::inventory::submit! {
            $crate::registry::TaskEntry($task)
        }
        $crate::__private::farl_core::register_env!(
            $crate::Task::name($task),
            $crate::Task::summary($task),
            $crate::TaskConfig,
            |cfg: $crate::TaskConfig, _ctx: &$crate::__private::farl_core::BuildContext| {
                $crate::registry::build($task, cfg)
            }
        );
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use farl_core::{registry, BuildContext};

    #[test]
    fn every_task_is_registered_under_its_name() {
        for task in Task::ALL {
            assert_eq!(Task::from_name(task.name()).unwrap(), task);
            let env =
                registry::build_env(task.name(), &toml::Table::new(), &BuildContext::default())
                    .unwrap();
            assert_eq!(env.spec().name, task.name());
        }
        let names: Vec<_> = tasks().into_iter().map(|t| t.name()).collect();
        for task in Task::ALL {
            assert_eq!(names.iter().filter(|n| **n == task.name()).count(), 1);
        }
        let err = registry::build_env(
            "bounded-push",
            &toml::from_str("failure_ends_episod = false").unwrap(),
            &BuildContext::default(),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(err.contains("failure_ends_episod"), "{err}");
        for bad in ["max_episode_steps = 0", "max_episode_steps = 100000000"] {
            let err = registry::build_env(
                "bounded-push",
                &toml::from_str(bad).unwrap(),
                &BuildContext::default(),
            )
            .err()
            .unwrap()
            .to_string();
            assert!(
                err.contains("`max_episode_steps` must be in 1..=1000000"),
                "{err}"
            );
        }
    }
}
