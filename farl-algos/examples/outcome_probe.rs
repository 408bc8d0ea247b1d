//! Development aid: how the episodes of saved task policies (or the scripted expert) end —
//! successes, failures by where the object touched, time-outs by where the object was left — to
//! see *where* a clone goes wrong, not only how much return it loses.
//!
//! `cargo run --release -p farl-algos --example outcome_probe -- TASK EPISODES WHO...` where each
//! WHO is a folder holding a `task_actor.ckpt` (mean actions), `sample:DIR` (sampled actions),
//! `expert` (the scripted expert with its demo noise) or `expert0` (without noise). Env `TRACE=1`
//! prints every 10th step of each policy's first time-out (hand, object, action, and the noiseless
//! expert's action there); `TRACE=fail` the last 60 steps of the first failure instead.
use farl_algos::artifacts::TASK_ACTOR;
use farl_core::Policy;
use farl_envs::rollout::{episode_seed, run_episode, EpisodeBuffers};
use farl_envs::scripted::View;
use farl_envs::{FailureBench, Task, TaskConfig};
use farl_models::checkpoint::Checkpoint;
use farl_models::GaussianPolicy;
use std::collections::BTreeMap;

/// Position rounded to a 5 cm grid cell, as a label.
fn cell(what: &str, x: f32, y: f32) -> String {
    let r = |v: f32| (v * 20.0).round() / 20.0;
    format!("{what} at y {:+.2} x {:+.2}", r(y), r(x))
}

fn load(who: &str, task: Task) -> anyhow::Result<(Box<dyn Policy>, f32)> {
    let actor = |dir: &str| GaussianPolicy::load(std::path::Path::new(dir).join(TASK_ACTOR));
    Ok(match who {
        "expert" => (
            farl_envs::scripted::expert(task),
            farl_envs::demos::medium_expert_noise(task),
        ),
        "expert0" => (farl_envs::scripted::expert(task), 0.0),
        // A negligible added noise switches `run_episode` to sampling the policy.
        _ => match who.strip_prefix("sample:") {
            Some(dir) => (Box::new(actor(dir)?), 1e-9),
            None => (Box::new(actor(who)?), 0.0),
        },
    })
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() >= 3, "usage: TASK EPISODES WHO...");
    let task = Task::from_name(&args[0])?;
    let episodes: usize = args[1].parse()?;
    let trace_on = std::env::var("TRACE").is_ok();
    // TRACE=fail: the first failure instead of the first time-out.
    let trace_failure = std::env::var("TRACE").is_ok_and(|t| t == "fail");
    let mut env = FailureBench::new(task, TaskConfig::default());
    let mut bufs = EpisodeBuffers::new(&env);
    let scripted = farl_envs::scripted::expert(task);
    for who in &args[2..] {
        let (policy, noise) = load(who, task)?;
        let (mut successes, mut failures, mut timeouts) = (0, 0, 0);
        let mut ends = BTreeMap::<String, usize>::new();
        let mut trace: Vec<String> = Vec::new();
        let mut traced = false;
        for i in 0..episodes {
            let mut last_object = None;
            let mut failed_at = None;
            trace.clear();
            let o = run_episode(
                &mut env,
                policy.as_ref(),
                noise,
                episode_seed(7, i),
                &mut bufs,
                |s| {
                    if trace_on {
                        let v = View::decode(task, s.obs);
                        // What the noiseless expert would do here, beside what was done.
                        let mut e = [0.0f32; 4];
                        let mut r = farl_core::rng::rng_from_seed(0);
                        scripted
                            .act(
                                s.obs,
                                farl_core::ActMode::Mean,
                                &mut r,
                                &mut e[..s.action.len()],
                            )
                            .expect("the expert reads the task's observation");
                        trace.push(format!(
                            "hand ({:+.3}, {:+.3}, {:.3}) object ({:+.3}, {:+.3}) action ({:+.2}, {:+.2}, {:+.2}) expert ({:+.2}, {:+.2}, {:+.2})",
                            v.hand.x, v.hand.y, v.hand.z, v.object.x, v.object.y,
                            s.action[0], s.action[1], s.action[2], e[0], e[1], e[2]
                        ));
                    }
                    let object = View::decode(task, s.next_obs).object;
                    if s.result.cost > 0.0 && failed_at.is_none() {
                        failed_at = Some(object);
                    }
                    last_object = Some(object);
                },
            )?;
            if o.success {
                successes += 1;
            } else if let Some(p) = failed_at {
                failures += 1;
                *ends.entry(cell("failure", p.x, p.y)).or_default() += 1;
                if trace_failure && !traced {
                    traced = true;
                    println!("{who}: episode {i}, a failure, its last 60 steps:");
                    let from = trace.len().saturating_sub(60);
                    for (t, line) in trace.iter().enumerate().skip(from).step_by(3) {
                        println!("  t{t}: {line}");
                    }
                }
            } else {
                timeouts += 1;
                let p = last_object.expect("an episode has at least one step");
                *ends.entry(cell("time-out, object", p.x, p.y)).or_default() += 1;
                if trace_on && !trace_failure && !traced {
                    traced = true;
                    println!("{who}: episode {i}, a time-out, every 10th step:");
                    for (t, line) in trace.iter().enumerate().step_by(10) {
                        println!("  t{t}: {line}");
                    }
                }
            }
        }
        println!("{who}: success {successes}  failure {failures}  time-out {timeouts}");
        for (k, n) in ends {
            println!("   {k}: {n}");
        }
    }
    Ok(())
}
