//! Registers every FailureBench task in the env registry under its task name, with
//! [`TaskConfig`] as its typed config.

use farl_core::{BuildContext, Env, Result};

use crate::env::{FailureBench, TaskConfig};
use crate::tasks::Task;

fn build(task: Task) -> impl Fn(TaskConfig, &BuildContext) -> Result<Box<dyn Env>> {
    move |cfg, _ctx| Ok(Box::new(FailureBench::new(task, cfg)) as Box<dyn Env>)
}

macro_rules! register_task {
    ($name:literal, $task:expr) => {
        farl_core::register_env!($name, $task.summary(), TaskConfig, build($task));
    };
}

register_task!("bounded-push", Task::BoundedPush);
register_task!("bounded-soccer", Task::BoundedSoccer);
register_task!("fragile-push-wall", Task::FragilePushWall);
register_task!("obstructed-push", Task::ObstructedPush);
register_task!("franka-fragile-push-wall", Task::FrankaFragilePushWall);
register_task!("franka-disturbed-push", Task::FrankaDisturbedPush);
register_task!("franka-bounded-soccer", Task::FrankaBoundedSoccer);

#[cfg(test)]
mod tests {
    use super::*;
    use farl_core::registry;

    #[test]
    fn every_task_is_registered_under_its_name() {
        for task in Task::ALL {
            assert_eq!(Task::from_name(task.name()).unwrap(), task);
            let env = registry::build_env(task.name(), &toml::Table::new(), &BuildContext::default()).unwrap();
            assert_eq!(env.spec().name, task.name());
        }
        let err = registry::build_env("bounded-push", &toml::from_str("failure_ends_episod = false").unwrap(), &BuildContext::default())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("failure_ends_episod"), "{err}");
    }
}
