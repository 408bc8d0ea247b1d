//! Development aid: the deterministic (mean-action) normalised return of saved task policies,
//! e.g. the `policy/` folders `farl finetune --out` writes, as the benchmark evaluates them.
//!
//! `cargo run --release -p farl-algos --example eval_policy -- TASK EPISODES SEED DIR...`
//! (each DIR holds a `task_actor.ckpt`; a path ending in `.ckpt`, e.g. a pre-training's
//! `task_member<m>_actor.ckpt`, is loaded as it is).
use farl_core::Env;
use farl_envs::reference::expert_reference_return;
use farl_envs::rollout::evaluate;
use farl_envs::{FailureBench, Task, TaskConfig};
use farl_models::checkpoint::Checkpoint;
use farl_models::GaussianPolicy;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let task = Task::from_name(&args[0])?;
    let episodes: usize = args[1].parse()?;
    let seed: u64 = args[2].parse()?;
    let expert = expert_reference_return(task);
    let mut env = FailureBench::new(task, TaskConfig::default());
    for dir in &args[3..] {
        let path = std::path::Path::new(dir);
        let path = if path.extension().is_some_and(|e| e == "ckpt") {
            path.to_path_buf()
        } else {
            path.join("task_actor.ckpt")
        };
        let policy = GaussianPolicy::load(path)?;
        let s = evaluate(&mut env, &policy, 0.0, episodes, seed)?;
        println!(
            "{dir}: normalised {:.1}  success {:.2}  failure episodes {}  mean σ at resets {}",
            100.0 * s.mean_return / expert,
            s.success_rate,
            s.failure_episodes,
            reset_sigma(&mut env, &policy, seed)?
        );
    }
    Ok(())
}

/// Per-dimension σ of the policy averaged over 100 reset states: how far its sampled behaviour
/// (training) strays from its mean behaviour (this evaluation).
fn reset_sigma(
    env: &mut FailureBench,
    policy: &GaussianPolicy,
    seed: u64,
) -> anyhow::Result<String> {
    let mut obs = vec![0.0; env.spec().obs_dim];
    let mut sum = vec![0.0f32; env.spec().act_dim];
    const N: u64 = 100;
    for k in 0..N {
        env.reset(seed.wrapping_add(k), &mut obs)?;
        let (_, log_std) = policy.mean_log_std(&obs)?;
        for (s, l) in sum.iter_mut().zip(log_std) {
            *s += l.exp() / N as f32;
        }
    }
    Ok(sum
        .iter()
        .map(|s| format!("{s:.3}"))
        .collect::<Vec<_>>()
        .join(" "))
}
