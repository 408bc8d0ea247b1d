//! Development aid: compares render's episode trace with a rollout episode.
use farl_envs::rollout::{run_episode, EpisodeBuffers};
use farl_envs::{render, scripted, FailureBench, Task, TaskConfig};
fn main() {
    let task = Task::FrankaDisturbedPush;
    let seed = 10776875482863484986u64;
    let p = scripted::expert(task);
    for _ in 0..2 {
        let t = render::trace_episode(task, p.as_ref(), 0.0, seed).unwrap();
        println!("render: {:?}", t.outcome);
        let mut env = FailureBench::new(task, TaskConfig::default());
        let mut b = EpisodeBuffers::new(&env);
        println!("rollout: {:?}", run_episode(&mut env, p.as_ref(), 0.0, seed, &mut b, |_| {}).unwrap());
    }
}
