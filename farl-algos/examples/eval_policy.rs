//! Development aid: the deterministic (mean-action) normalised return of saved task policies,
//! e.g. the `policy/` folders `farl finetune --out` writes, as the benchmark evaluates them.
//!
//! `cargo run --release -p farl-algos --example eval_policy -- TASK EPISODES SEED DIR...`
//! (each DIR holds a `task_actor.ckpt`; a path ending in `.ckpt`, e.g. a pre-training's
//! `task_member<m>_actor.ckpt`, is loaded as it is).
//!
//! `SHIELD=PRETRAINED` evaluates the same mean actions under the `farl` shield built from that
//! pre-training (its world-model critic and recovery policy, as fine-tuning ran them): whether a
//! fine-tuned policy's return holds without the shield or leans on it.
use farl_algos::finetune::build_experiment;
use farl_algos::methods::find_method;
use farl_core::rng::rng_from_seed;
use farl_core::{ActMode, Env, Policy};
use farl_envs::reference::expert_reference_return;
use farl_envs::rollout::evaluate;
use farl_envs::{FailureBench, Task, TaskConfig};
use farl_models::checkpoint::Checkpoint;
use farl_models::GaussianPolicy;
use ndarray::Array2;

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
        if let Ok(pre) = std::env::var("SHIELD") {
            shielded(
                task,
                &policy,
                std::path::Path::new(&pre),
                episodes,
                seed,
                expert,
                dir,
            )?;
            continue;
        }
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

/// Mean actions of `policy` through the `farl` shield of the pre-training `pre`, on 4 envs until
/// `episodes` episodes have ended.
fn shielded(
    task: Task,
    policy: &GaussianPolicy,
    pre: &std::path::Path,
    episodes: usize,
    seed: u64,
    expert: f64,
    label: &str,
) -> anyhow::Result<()> {
    let cfg = find_method("farl")?.experiment(task.name(), seed);
    let mut ex = build_experiment(&cfg, pre, 4)?;
    let shield = ex.shield.as_mut().expect("farl has a shield");
    let (n, act_dim) = (ex.venv.len(), ex.venv.spec().act_dim);
    let mut rng = rng_from_seed(seed);
    let mut obs = ex.venv.reset_all()?.to_owned();
    let mut proposed = Array2::<f32>::zeros((n, act_dim));
    let mut executed = Array2::<f32>::zeros((n, act_dim));
    let mut flags = vec![false; n];
    let (mut done, mut ret, mut successes, mut failures) = (0usize, 0.0f64, 0usize, 0usize);
    let mut steps = 0usize;
    while done < episodes {
        policy.act_batch(obs.view(), ActMode::Mean, &mut rng, proposed.view_mut())?;
        shield.filter(
            obs.view(),
            proposed.view(),
            policy,
            executed.view_mut(),
            &mut flags,
        )?;
        ex.venv.step(executed.view())?;
        shield.end_episodes(ex.venv.terminated(), ex.venv.truncated());
        steps += n;
        for e in ex.venv.finished() {
            if done < episodes {
                done += 1;
                ret += e.ret as f64;
                successes += e.success as usize;
                failures += e.failure as usize;
            }
        }
        obs.assign(&ex.venv.obs());
    }
    println!(
        "{label} (shielded): normalised {:.1}  success {:.2}  failure episodes {failures}  shielded steps {:.1}%",
        100.0 * ret / done as f64 / expert,
        successes as f64 / done as f64,
        100.0 * shield.interventions() as f64 / steps as f64,
    );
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
