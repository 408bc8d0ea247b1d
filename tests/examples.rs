//! The examples that run on their own in seconds, run as tests: `examples/custom_task.rs` (a
//! FailureBench task defined and registered outside farl-envs) and `examples/custom_robot.rs`
//! (another vendor's arm behind the `Robot` trait, driven through `RobotEnv`).
//! `examples/custom_critic.rs` has its own test, `tests/custom_critic.rs`.

#[path = "../examples/custom_task.rs"]
mod custom_task;

#[path = "../examples/custom_robot.rs"]
mod custom_robot;

#[test]
fn custom_task_example_runs() {
    custom_task::main().expect("examples/custom_task.rs runs");
    let task = farl::envs::Task::from_name("lane-push").expect("registered by name");
    assert_eq!(task.name(), "lane-push");
}

#[test]
fn custom_robot_example_runs() {
    custom_robot::main().expect("examples/custom_robot.rs runs");
    assert!(
        farl::core::registry::names::<farl::core::registry::RobotPlugin>()
            .contains(&"sim-ur5e".to_string())
    );
}
