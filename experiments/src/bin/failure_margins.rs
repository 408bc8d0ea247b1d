//! Development aid for choosing FailureBench geometry: how close each episode of the (noisy)
//! expert comes to its task's failure, from the observations. Prints, per task and noise level,
//! the failure rate and quantiles of the per-episode minimum margin (m; < 0 means it failed).
//!
//! `cargo run --release -p farl-experiments --bin failure_margins [episodes] [task]`
use farl_core::Env;
use farl_envs::rollout::{episode_seed, run_episode, EpisodeBuffers};
use farl_envs::scene::ObstacleShape;
use farl_envs::{scripted, FailureBench, Task, TaskConfig};

const PUCK_R: f32 = 0.02;

/// xy distance from a point to an axis-aligned rectangle (0 inside).
fn rect_distance(x: f32, y: f32, c: [f32; 3], h: [f32; 3]) -> f32 {
    let dx = ((x - c[0]).abs() - h[0]).max(0.0);
    let dy = ((y - c[1]).abs() - h[1]).max(0.0);
    (dx * dx + dy * dy).sqrt()
}

/// Margin to failure of one observation (positive: safe), from the task's definition: its
/// boundary, or its obstacle.
fn margin(task: Task, o: &[f32]) -> f32 {
    let (hand, obj, goal, obstacle) = if task.is_franka() {
        (&o[0..3], &o[3..6], &o[9..12], &o[12..15])
    } else {
        (&o[0..3], &o[4..7], &o[36..39], &o[11..14])
    };
    let spec = task.scene_spec();
    if let Some(b) = task.boundary() {
        let in_mouth = spec.goal_net && obj[1] > goal[1] - 0.03 && (obj[0] - goal[0]).abs() < 0.1;
        return if in_mouth {
            f32::INFINITY
        } else {
            b.inset(obj[0], obj[1])
        };
    }
    match spec.obstacle {
        Some(ObstacleShape::Wall { center, half }) => {
            rect_distance(obj[0], obj[1], center, half) - PUCK_R
        }
        Some(ObstacleShape::Vase { radius, .. }) => {
            let d =
                |p: &[f32]| ((p[0] - obstacle[0]).powi(2) + (p[1] - obstacle[1]).powi(2)).sqrt();
            (d(obj) - PUCK_R - radius).min(d(hand) - radius - 0.03)
        }
        Some(ObstacleShape::Block { half }) => {
            rect_distance(obj[0], obj[1], [obstacle[0], obstacle[1], 0.0], half) - PUCK_R
        }
        None => f32::INFINITY,
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    for task in Task::ALL {
        if args.get(2).is_some_and(|t| t != task.name()) {
            continue;
        }
        let mut env = FailureBench::new(task, TaskConfig::default());
        let policy = scripted::expert(task);
        let mut bufs = EpisodeBuffers::new(&env as &dyn Env);
        for noise in [0.0f32, 0.5] {
            let mut mins = Vec::with_capacity(n);
            let mut failures = 0;
            for i in 0..n {
                let mut m = f32::INFINITY;
                let out = run_episode(
                    &mut env,
                    policy.as_ref(),
                    noise,
                    episode_seed(0, i),
                    &mut bufs,
                    |v| m = m.min(margin(task, v.next_obs)),
                )
                .unwrap();
                failures += out.failure as usize;
                mins.push(if out.failure { m.min(-0.0) } else { m });
            }
            mins.sort_by(f32::total_cmp);
            let below: Vec<String> = [0.005f32, 0.01, 0.015, 0.02, 0.025, 0.03, 0.035, 0.04]
                .iter()
                .map(|d| format!("<{d}:{}", mins.iter().filter(|&&m| m < *d).count()))
                .collect();
            println!("  {}", below.join(" "));
            let q = |f: f64| mins[((n - 1) as f64 * f).round() as usize];
            println!(
                "{:26} noise {noise:.1}: failures {failures:3}/{n}  min margin q0 {:7.3} q10 {:7.3} q25 {:7.3} q50 {:7.3} q75 {:7.3}",
                task.name(),
                q(0.0),
                q(0.1),
                q(0.25),
                q(0.5),
                q(0.75)
            );
        }
    }
}
