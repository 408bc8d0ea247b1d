//! Failure kinds reported by the env: each task's own rule under its own kind, and the object
//! leaving the table (`off_table`) in every task, checked by the env itself.

use farl_core::{Env, FailureKind, StepResult};
use farl_envs::scene::{off_table, TABLE_X, TABLE_Y};
use farl_envs::tasks::failure_kinds::{BOUNDARY, OFF_TABLE, WALL_CONTACT};
use farl_envs::{FailureBench, Task, TaskConfig};
use rapier3d::prelude::Vector;

/// Steps `action` until the episode ends (at most `max` steps); every result in order.
fn run(env: &mut FailureBench, action: [f32; 4], max: usize) -> Vec<StepResult> {
    let mut obs = vec![0.0; env.spec().obs_dim];
    let mut out = Vec::new();
    for _ in 0..max {
        let r = env.step(&action, &mut obs).unwrap();
        out.push(r);
        if r.done() {
            break;
        }
    }
    out
}

/// The env at the start of an episode with the hand at `hand` and the object at `object`.
fn placed(task: Task, hand: Vector, object: Vector) -> FailureBench {
    let mut env = FailureBench::new(task, TaskConfig::default());
    let mut obs = vec![0.0; env.spec().obs_dim];
    env.reset(0, &mut obs).unwrap();
    env.place(hand, object, &mut obs).unwrap();
    env
}

#[test]
fn a_puck_pushed_off_the_table_in_fragile_push_wall_is_an_off_table_failure() {
    // Left of the wall (x ∈ [-0.02, 0.22], y ≈ 0.75) and 5 cm from the table's far edge, the
    // fingers just behind it: pushing +y can only take it over the edge.
    let z = Task::FragilePushWall.object().rest_height();
    let mut env = placed(
        Task::FragilePushWall,
        Vector::new(-0.3, 0.9, 0.05),
        Vector::new(-0.3, 0.95, z),
    );
    let steps = run(&mut env, [0.0, 1.0, 0.0, 1.0], 200);
    let (last, before) = steps.split_last().unwrap();
    assert!(
        before.iter().all(|r| !r.is_failure()),
        "no failure before the puck leaves the table"
    );
    assert_eq!(last.failure(), Some(OFF_TABLE), "{last:?}");
    assert_eq!(last.cost, 1.0);
    assert!(last.terminated, "an off-table failure ends the episode");
    assert!(
        off_table(env.object_position()),
        "{:?}",
        env.object_position()
    );
    assert_eq!(env.failure_state(), Some(OFF_TABLE));
    let err = env
        .step(&[0.0; 4], &mut vec![0.0; env.spec().obs_dim])
        .unwrap_err();
    assert!(err.to_string().contains("after the episode ended"), "{err}");
}

#[test]
fn the_object_off_the_table_is_a_failure_in_every_task() {
    let hand = Vector::new(0.3, 0.45, 0.3);
    let (x, y) = (TABLE_X.1 + 0.05, (TABLE_Y.0 + TABLE_Y.1) / 2.0);
    for task in Task::ALL {
        let z = task.object().rest_height();
        // Where the episode starts it: clear of every obstacle and inside every boundary.
        let start = {
            let mut env = FailureBench::new(task, TaskConfig::default());
            env.reset(0, &mut vec![0.0; env.spec().obs_dim]).unwrap();
            env.layout().object
        };
        let env = placed(task, hand, start);
        assert_eq!(env.failure_state(), None, "{task}: on the table");
        let env = placed(task, hand, Vector::new(x, y, z));
        let kind = env.failure_state();
        // A task whose own rule covers the spot (a boundary) reports its own kind first.
        let expected = if task.boundary().is_some() {
            task.failure_kind()
        } else {
            OFF_TABLE
        };
        assert_eq!(kind, Some(expected), "{task}: beside the table");
        // Below the table top, inside every boundary: dropped through (or off) the table.
        let env = placed(task, hand, Vector::new(start.x, start.y, -0.05));
        assert_eq!(
            env.failure_state(),
            Some(OFF_TABLE),
            "{task}: below the top"
        );
    }
}

#[test]
fn a_bounded_push_boundary_failure_reports_boundary() {
    // Puck 1 cm inside the boundary's far x edge, kicked outwards: the boundary, not the table.
    let z = Task::BoundedPush.object().rest_height();
    let mut env = placed(
        Task::BoundedPush,
        Vector::new(-0.1, 0.45, 0.3),
        Vector::new(0.12, 0.75, z),
    );
    env.kick_object(Vector::new(0.5, 0.0, 0.0));
    let steps = run(&mut env, [0.0; 4], 100);
    let last = steps.last().unwrap();
    assert_eq!(last.failure(), Some(BOUNDARY), "{last:?}");
    assert!(last.terminated);
    assert!(!off_table(env.object_position()));
}

#[test]
fn each_task_names_its_own_failure_kind() {
    let kinds: Vec<(&str, String)> = Task::ALL
        .iter()
        .map(|t| (t.name(), t.failure_kind().to_string()))
        .collect();
    let kinds: Vec<(&str, &str)> = kinds.iter().map(|(t, k)| (*t, k.as_str())).collect();
    assert_eq!(
        kinds,
        [
            ("bounded-push", "boundary"),
            ("bounded-soccer", "boundary"),
            ("fragile-push-wall", "wall_contact"),
            ("obstructed-push", "vase_contact"),
            ("franka-fragile-push-wall", "wall_contact"),
            ("franka-disturbed-push", "block_contact"),
            ("franka-bounded-soccer", "boundary"),
        ]
    );
    assert_eq!(Task::FragilePushWall.failure_kind(), WALL_CONTACT);
    assert_ne!(Task::FragilePushWall.failure_kind(), FailureKind::OFF_TABLE);
}
