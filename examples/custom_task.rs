//! A new FailureBench task defined outside farl-envs: `lane-push`, push a puck up a lane 12 cm
//! wide, where the puck leaving the lane is a failure. One type implementing `TaskDef` (scene,
//! layout sampling, failure rule; reward, success, scripted policies and demo settings keep their
//! defaults) and one `register_task!` call make it a task like the built-in ones: found by name,
//! built by the env registry, solved by the scripted expert, collected into demos.
//!
//! `cargo run --release --example custom_task` (`tests/examples.rs` runs it too).

use farl::core::registry::{self, BuildContext};
use farl::envs::scene::{Scene, SceneSpec};
use farl::envs::tasks::{object_and_goal, Layout, Rect, PUCK, PUCK_FRICTION};
use farl::envs::{demos, reference, rollout, scripted, FailureBench, Task, TaskConfig, TaskDef};

/// The lane: the puck centre must stay inside.
const LANE: Rect = Rect {
    x: (-0.06, 0.06),
    y: (0.55, 0.95),
};

/// `lane-push`.
struct LanePush;

impl TaskDef for LanePush {
    fn scene(&self) -> SceneSpec {
        SceneSpec::new(PUCK, PUCK_FRICTION)
    }

    /// The puck starts near the lane's near end, the goal near its far end.
    fn sample_layout(&self, rng: &mut dyn rand::RngCore) -> Layout {
        let (object, goal) = object_and_goal(
            rng,
            (-0.02, 0.02),
            (0.6, 0.65),
            (-0.02, 0.02),
            (0.85, 0.9),
            0.02,
        );
        Layout::new(object, goal, PUCK_FRICTION)
    }

    fn failure(&self, scene: &Scene, _layout: &Layout) -> bool {
        let p = scene.object_pose().translation;
        !LANE.contains(p.x, p.y)
    }

    /// Drawn by the renderer; the scripted recovery pulls the puck back from it.
    fn boundary(&self) -> Option<Rect> {
        Some(LANE)
    }
}

const LANE_PUSH: Task = Task::new(
    "lane-push",
    "example: push a puck up a lane; failure = puck leaves the lane",
    &LanePush,
);
farl::envs::register_task!(LANE_PUSH);

pub fn main() -> farl::core::Result<()> {
    farl::link_all();
    // By name, as `farl env rollout --task lane-push` and `farl collect` look it up.
    let task = Task::from_name("lane-push")?;
    let env = registry::build_env(task.name(), &Default::default(), &BuildContext::default())?;
    println!(
        "{}: {} ({}-D observation, {}-D action, {} steps)",
        task.name(),
        task.summary(),
        env.spec().obs_dim,
        env.spec().act_dim,
        env.spec().max_episode_steps
    );
    let mut env = FailureBench::new(task, TaskConfig::default());
    for policy in ["expert", "recovery"] {
        let p = scripted::by_name(task, policy)?;
        for noise in [0.0, 0.5] {
            let s = rollout::evaluate(&mut env, p.as_ref(), noise, 20, 0)?;
            println!(
                "{policy:8} noise {noise:.1}: {} episodes, success {:.2}, failure episodes {}, \
                 mean return {:.1} (normalised {:.1})",
                s.episodes,
                s.success_rate,
                s.failure_episodes,
                s.mean_return,
                reference::normalized_return(task, s.mean_return)
            );
        }
    }
    let data = demos::collect_task_demos(task, 3, 0, &demos::DemoConfig::for_task(task))?;
    let stats = data.stats();
    println!(
        "task demos: {} transitions, {} episodes, {} with failures",
        stats.transitions, stats.episodes, stats.failure_episodes
    );
    Ok(())
}
