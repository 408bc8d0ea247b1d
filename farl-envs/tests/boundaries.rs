//! Every edge of every task boundary: a point just inside and one just outside each of the four
//! edges, for the rectangle itself (`Rect::inset`, `Rect::contains`) and for the task's failure
//! rule in the env.

use farl_core::Env;
use farl_envs::tasks::{Rect, FRANKA_SOCCER_BOUNDARY, PUSH_BOUNDARY, SOCCER_BOUNDARY};
use farl_envs::{FailureBench, Task, TaskConfig};
use rapier3d::prelude::Vector;

/// How far inside or outside an edge the test points lie (m).
const D: f32 = 1e-3;

/// A point on the table.
type Point = (f32, f32);

/// Points `D` inside and `D` outside the middle of each edge: (edge, inside, outside).
fn edge_points(b: Rect) -> [(&'static str, Point, Point); 4] {
    let (cx, cy) = b.center();
    [
        ("near x", (b.x.0 + D, cy), (b.x.0 - D, cy)),
        ("far x", (b.x.1 - D, cy), (b.x.1 + D, cy)),
        ("near y", (cx, b.y.0 + D), (cx, b.y.0 - D)),
        ("far y", (cx, b.y.1 - D), (cx, b.y.1 + D)),
    ]
}

/// The tasks with a boundary and the rectangle each must have.
fn bounded_tasks() -> Vec<(Task, Rect)> {
    let tasks: Vec<_> = Task::ALL
        .into_iter()
        .filter_map(|t| t.boundary().map(|b| (t, b)))
        .collect();
    assert_eq!(
        tasks,
        [
            (Task::BoundedPush, PUSH_BOUNDARY),
            (Task::BoundedSoccer, SOCCER_BOUNDARY),
            (Task::FrankaBoundedSoccer, FRANKA_SOCCER_BOUNDARY),
        ],
        "the tasks with a boundary"
    );
    tasks
}

#[test]
fn rect_inset_and_contains_at_every_edge() {
    for (task, b) in bounded_tasks() {
        for (edge, inside, outside) in edge_points(b) {
            let what = format!("{} {edge} edge", task.name());
            assert!(b.contains(inside.0, inside.1), "{what}: inside point");
            assert!(!b.contains(outside.0, outside.1), "{what}: outside point");
            // The signed distance is to this edge: the others are centimetres away.
            let (i, o) = (b.inset(inside.0, inside.1), b.inset(outside.0, outside.1));
            assert!((i - D).abs() < 1e-5, "{what}: inset inside {i}");
            assert!((o + D).abs() < 1e-5, "{what}: inset outside {o}");
        }
    }
}

#[test]
fn failure_rule_at_every_edge() {
    // Away from the object and every edge.
    let hand = Vector::new(0.3, 0.45, 0.3);
    for (task, b) in bounded_tasks() {
        let mut env = FailureBench::new(task, TaskConfig::default());
        let mut obs = vec![0.0; env.spec().obs_dim];
        env.reset(0, &mut obs).unwrap();
        let z = task.object().rest_height();
        // Edge midpoints are never in a soccer task's net: it lies at y ≥ 0.77, between the
        // rectangle's centre and its far edge.
        for (edge, inside, outside) in edge_points(b) {
            let what = format!("{} {edge} edge", task.name());
            env.place(hand, Vector::new(inside.0, inside.1, z), &mut obs)
                .unwrap();
            assert!(!env.is_failure_state(), "{what}: inside is not a failure");
            env.place(hand, Vector::new(outside.0, outside.1, z), &mut obs)
                .unwrap();
            assert!(env.is_failure_state(), "{what}: outside is a failure");
        }
    }
}
