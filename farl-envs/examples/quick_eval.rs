//! Prints expert and noisy-expert numbers for every task (development aid; the CLI's
//! `farl env rollout` is the user-facing form).
use farl_envs::rollout::evaluate;
use farl_envs::{scripted, FailureBench, Task, TaskConfig};
use rapier3d::prelude::Vector;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let episodes: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(20);
    let noise: f32 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(0.0);
    let only = args.get(3).cloned();
    for task in Task::ALL {
        if only.as_deref().is_some_and(|o| o != task.name()) {
            continue;
        }
        let mut env = FailureBench::new(task, TaskConfig::default());
        let p = scripted::expert(task);
        let t = std::time::Instant::now();
        let s = evaluate(&mut env, p.as_ref(), noise, episodes, 1).unwrap();
        if args.get(4).is_some() {
            let mut bufs = farl_envs::rollout::EpisodeBuffers::new(&env);
            for i in 0..episodes {
                let seed = farl_envs::rollout::episode_seed(1, i);
                // Where the object started and where it was at the last step (the failure's place).
                let (mut start, mut last) = (None, Vector::ZERO);
                let o = farl_envs::rollout::run_episode(
                    &mut env,
                    p.as_ref(),
                    noise,
                    seed,
                    &mut bufs,
                    |s| {
                        start.get_or_insert_with(|| scripted::View::decode(task, s.obs).object);
                        last = scripted::View::decode(task, s.next_obs).object;
                    },
                )
                .unwrap();
                if !o.success || o.failure {
                    let s0 = start.unwrap_or_default();
                    println!(
                        "  bad episode {i} seed {seed}: object ({:.3}, {:.3}) -> ({:.3}, {:.3}) at step {}: {o:?}",
                        s0.x, s0.y, last.x, last.y, o.length
                    );
                }
            }
        }
        println!(
            "{:26} noise {noise:.2}: success {:.2} failures {:3}/{} return {:7.1} len {:5.1}  ({:.1}s)",
            task.name(), s.success_rate, s.failure_episodes, s.episodes, s.mean_return, s.mean_length,
            t.elapsed().as_secs_f32()
        );
    }
}
