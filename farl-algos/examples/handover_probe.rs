//! Development aid: how well does a hand-over rule pick the task-policy member to hand over?
//! Reads the members a `farl pretrain` saved (`task_member<m>_actor.ckpt`), runs each for
//! `EPISODES` real episodes on the hand-over's seed stream, and scores rules by resampling those
//! episodes: the real return (the pre-training's own 100-episode evaluation) of the member each
//! rule picks, averaged over resamples, and how often that member beats the demos.
//!
//! `cargo run --release -p farl-algos --example handover_probe -- TASK SEED PRETRAIN_DIR DATA_DIR [EPISODES]`
//! (SEED: the `farl pretrain --seed` of that folder; EPISODES per member, 240).
use farl_algos::artifacts::task_member_actor;
use farl_algos::pretrain::load_data_dir;
use farl_core::rng::{derive_seed, rng_from_seed};
use farl_core::DemoKind;
use farl_envs::reference::{expert_reference_return, mean_normalized_return};
use farl_envs::rollout::{episode_seed, evaluate, run_episode, EpisodeBuffers};
use farl_envs::{FailureBench, Task, TaskConfig};
use farl_models::checkpoint::Checkpoint;
use farl_models::GaussianPolicy;
use rand::Rng;

/// A rule: given per-member episode returns drawn on demand, the member it hands over and the
/// episodes it spent.
type Rule = fn(&mut dyn FnMut(usize) -> f64, usize) -> (usize, usize);

fn mean_of(draw: &mut dyn FnMut(usize) -> f64, m: usize, n: usize) -> f64 {
    (0..n).map(|_| draw(m)).sum::<f64>() / n as f64
}

/// Every member `n` episodes, best mean.
fn eval_all<const N: usize>(draw: &mut dyn FnMut(usize) -> f64, k: usize) -> (usize, usize) {
    let means: Vec<f64> = (0..k).map(|m| mean_of(draw, m, N)).collect();
    let best = (0..k)
        .max_by(|&a, &b| means[a].total_cmp(&means[b]))
        .unwrap();
    (best, N * k)
}

/// Successive halving over all members with a total budget of `B` episodes.
fn halving<const B: usize>(draw: &mut dyn FnMut(usize) -> f64, k: usize) -> (usize, usize) {
    let rounds = (k as f64).log2().ceil().max(1.0) as usize;
    let mut alive: Vec<usize> = (0..k).collect();
    let mut sums = vec![0.0f64; k];
    let mut counts = vec![0usize; k];
    let mut spent = 0;
    while alive.len() > 1 {
        let n = (B / (alive.len() * rounds)).max(1);
        for &m in &alive {
            for _ in 0..n {
                sums[m] += draw(m);
            }
            counts[m] += n;
            spent += n;
        }
        alive.sort_by(|&a, &b| {
            (sums[b] / counts[b] as f64).total_cmp(&(sums[a] / counts[a] as f64))
        });
        alive.truncate(alive.len().div_ceil(2));
    }
    (alive[0], spent)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let task = Task::from_name(&args[0])?;
    let seed: u64 = args[1].parse()?;
    let dir = std::path::PathBuf::from(&args[2]);
    let data = load_data_dir(std::path::Path::new(&args[3]))?;
    let episodes: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(240);
    let demos = mean_normalized_return(task, &data.filter_kind(DemoKind::Task));
    let expert = expert_reference_return(task);
    let mut members = Vec::new();
    while let Ok(p) = GaussianPolicy::load(dir.join(task_member_actor(members.len()))) {
        members.push(p);
    }
    anyhow::ensure!(
        members.len() >= 2,
        "fewer than two members in {}",
        dir.display()
    );
    let mut env = FailureBench::new(task, TaskConfig::default());
    let mut bufs = EpisodeBuffers::new(&env);
    // What `farl pretrain` reports for a handed-over member, and its hand-over stream.
    let mut finals = Vec::new();
    let mut returns: Vec<Vec<f64>> = Vec::new();
    for (m, p) in members.iter().enumerate() {
        let f = evaluate(&mut env, p, 0.0, 100, derive_seed(seed, 7))?;
        finals.push(100.0 * f.mean_return / expert);
        let r: Vec<f64> = (0..episodes)
            .map(|i| {
                run_episode(
                    &mut env,
                    p,
                    0.0,
                    episode_seed(derive_seed(seed, 11), i),
                    &mut bufs,
                    |_| {},
                )
                .map(|o| 100.0 * o.ret as f64 / expert)
            })
            .collect::<farl_core::Result<_>>()?;
        println!(
            "member {m}: final evaluation {:.1}  hand-over stream {:.1} over {episodes}, first 30 {:.1}",
            finals[m],
            r.iter().sum::<f64>() / episodes as f64,
            r[..30.min(episodes)].iter().sum::<f64>() / 30.min(episodes) as f64
        );
        returns.push(r);
    }
    let k = members.len();
    let best = finals.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    println!(
        "demos {demos:.1}; best member {best:.1}; {} of {k} members beat the demos",
        finals.iter().filter(|&&f| f >= demos).count()
    );
    let rules: [(&str, Rule); 6] = [
        ("all members × 15", eval_all::<15>),
        ("all members × 30", eval_all::<30>),
        ("all members × 60", eval_all::<60>),
        ("halving, 60 episodes", halving::<60>),
        ("halving, 120 episodes", halving::<120>),
        ("halving, 240 episodes", halving::<240>),
    ];
    let resamples = 2000;
    for (name, rule) in rules {
        let mut rng = rng_from_seed(derive_seed(seed, 99));
        let (mut total, mut wins, mut spent) = (0.0, 0usize, 0usize);
        for _ in 0..resamples {
            // Episodes drawn with replacement from each member's stream: another hand-over seed.
            let mut draw = |m: usize| returns[m][rng.gen_range(0..episodes)];
            let (pick, n) = rule(&mut draw, k);
            total += finals[pick];
            wins += (finals[pick] >= demos) as usize;
            spent += n;
        }
        println!(
            "{name:>24}: handed-over real return {:.1}, beats the demos in {:.0}% of hand-overs, {} episodes",
            total / resamples as f64,
            100.0 * wins as f64 / resamples as f64,
            spent / resamples
        );
    }
    Ok(())
}
