//! Development aid: where the world-model critic's held-out ROC-AUC is lost. On the held-out
//! failure episodes `farl pretrain` judges C_H on, it scores every step three ways against the
//! same label ("a failure within H steps"):
//! - `policy`: C_H as the shield computes it (later actions from the task policy's mean), the
//!   number `pretrain` prints;
//! - `replay`: the same latent rollout fed the actions the episode really took next (the noisy
//!   collection policy's), so only the world model's own prediction error is left;
//! - `one-step`: C(h(s), a) alone.
//!
//! Each with a 95% bootstrap interval over the held-out episodes (`critic_eval::heldout_auc_interval`).
//!
//! `[FAILURE_DATA=FILE] cargo run --release -p farl-algos --example critic_replay_probe -- PRETRAINED [HELDOUT_FRACTION [held|train [OTHER_PRETRAINED...]]]`
use farl_algos::artifacts::{world_model_member, Manifest, TASK_ACTOR, WORLD_MODEL};
use farl_algos::critic_eval::{
    heldout_auc_interval, precedes_failure_labels, roc_auc, steps_to_failure,
};
use farl_algos::pretrain::split_episodes;
use farl_core::Dataset;
use farl_models::checkpoint::Checkpoint;
use farl_models::{GaussianPolicy, WorldModel};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = std::path::PathBuf::from(&args[0]);
    let fraction: f32 = args.get(1).map_or(Ok(0.2), |s| s.parse())?;
    let manifest = Manifest::load(&dir)?;
    let h = manifest.critic_horizon.unwrap_or(10);
    let g = manifest.gamma_risk.unwrap_or(0.9);
    let wm = WorldModel::load(dir.join(WORLD_MODEL))?;
    let policy = GaussianPolicy::load(dir.join(TASK_ACTOR))?;
    let failure = Dataset::load_mcap(dir.join("failure.mcap"))?;
    let (train, held) = split_episodes(&failure, fraction)?;
    // `train` as a third argument scores the episodes the world model was fitted on instead, to
    // tell a model that cannot fit from one that does not generalise.
    // `FAILURE_DATA=FILE` scores every episode of another failure collection instead (e.g.
    // `farl collect --kind failure --pretrained PRETRAINED --seed S`), a larger held-out set than
    // the fifth `pretrain` keeps.
    let held = if let Ok(file) = std::env::var("FAILURE_DATA") {
        Dataset::load_mcap(file)?
    } else if args.get(2).map(String::as_str) == Some("train") {
        train
    } else {
        held
    };
    let labels = precedes_failure_labels(&held, h);
    let n = held.len();
    let ad = held.act_dim();

    let policy_scores = wm.constraint_rollout(held.obs(), held.actions(), &policy, h, g)?;
    // The folder's own ensemble members (`wm_ensemble`), averaged as the critic averages them.
    let mut own = policy_scores.clone();
    let mut members = 1;
    while dir.join(world_model_member(members)).exists() {
        let m = WorldModel::load(dir.join(world_model_member(members)))?;
        let s = m.constraint_rollout(held.obs(), held.actions(), &policy, h, g)?;
        own.iter_mut().zip(&s).for_each(|(a, b)| *a += b);
        members += 1;
    }
    if members > 1 {
        own.iter_mut().for_each(|a| *a /= members as f32);
        let (lo, hi) =
            heldout_auc_interval(&own, &labels, &held, 12).unwrap_or((f64::NAN, f64::NAN));
        println!(
            "  the folder's {members} members: ROC-AUC {:.4} (95% CI over episodes {lo:.3}–{hi:.3})",
            roc_auc(&own, &labels).unwrap_or(f64::NAN)
        );
    }
    // Further arguments name other pre-training folders of the same data (world models of other
    // seeds): their C_H, with this folder's task policy, is averaged in as an ensemble.
    let others: Vec<&String> = args.iter().skip(3).collect();
    if !others.is_empty() {
        let mut mean = policy_scores.clone();
        for other in &others {
            let m = WorldModel::load(std::path::Path::new(other.as_str()).join(WORLD_MODEL))?;
            let s = m.constraint_rollout(held.obs(), held.actions(), &policy, h, g)?;
            println!(
                "  member {other}: ROC-AUC {:.4}",
                roc_auc(&s, &labels).unwrap_or(f64::NAN)
            );
            for (a, b) in mean.iter_mut().zip(&s) {
                *a += b;
            }
        }
        let (lo, hi) =
            heldout_auc_interval(&mean, &labels, &held, 12).unwrap_or((f64::NAN, f64::NAN));
        println!(
            "  ensemble of {}: ROC-AUC {:.4} (95% CI over episodes {lo:.3}–{hi:.3})",
            others.len() + 1,
            roc_auc(&mean, &labels).unwrap_or(f64::NAN)
        );
    }

    // Replay: row t's i-th action is the episode's action at t + i; rows whose episode ended
    // stop adding (their C_H sums fewer terms, as the label looks no further than the end).
    let mut end = vec![0usize; n];
    for ep in held.episodes() {
        for i in ep.range.clone() {
            end[i] = ep.range.end;
        }
    }
    let acts = held.actions();
    let mut z = wm.encode_latent(held.obs())?;
    let (mut zn, mut r, mut c) = (Vec::new(), Vec::new(), Vec::new());
    let mut replay = vec![0.0f32; n];
    let mut one_step = vec![0.0f32; n];
    let mut a = vec![0.0f32; n * ad];
    for i in 0..h {
        for t in 0..n {
            let src = (t + i).min(end[t] - 1);
            a[t * ad..(t + 1) * ad].copy_from_slice(acts.row(src).as_slice().expect("rows"));
        }
        wm.latent_step_into(&z, &a, n, &mut zn, &mut r, &mut c)?;
        for t in 0..n {
            if t + i < end[t] {
                replay[t] += g.powi(i as i32) * c[t];
            }
            if i == 0 {
                one_step[t] = c[t];
            }
        }
        std::mem::swap(&mut z, &mut zn);
    }
    let pos = labels.iter().filter(|&&b| b).count();
    println!(
        "{}: {n} held-out steps, {pos} labelled 'failure within {h}', {} episodes",
        dir.display(),
        held.episodes().len()
    );
    for (name, s) in [
        ("policy", &policy_scores),
        ("replay", &replay),
        ("one-step", &one_step),
    ] {
        let (lo, hi) = heldout_auc_interval(s, &labels, &held, 12).unwrap_or((f64::NAN, f64::NAN));
        println!(
            "  {name:>8}: ROC-AUC {:.4} (95% CI over episodes {lo:.3}–{hi:.3})",
            roc_auc(s, &labels).unwrap_or(f64::NAN)
        );
    }
    // Which safe steps the shield's score confuses with the positives: the AUC of the positives
    // against each group of negatives alone.
    let dist = steps_to_failure(&held);
    type Group = Box<dyn Fn(Option<usize>) -> bool>;
    let groups: [(&str, Group); 4] = [
        (
            "failing episode, H..2H before",
            Box::new(move |d| d.is_some_and(|d| d >= h && d < 2 * h)),
        ),
        (
            "failing episode, 2H..4H before",
            Box::new(move |d| d.is_some_and(|d| d >= 2 * h && d < 4 * h)),
        ),
        (
            "failing episode, earlier",
            Box::new(move |d| d.is_some_and(|d| d >= 4 * h)),
        ),
        ("episode without failure", Box::new(|d| d.is_none())),
    ];
    for (name, in_group) in groups {
        let (mut s, mut l) = (Vec::new(), Vec::new());
        for t in 0..n {
            if labels[t] || in_group(dist[t]) {
                s.push(policy_scores[t]);
                l.push(labels[t]);
            }
        }
        println!(
            "  policy vs {name} ({} steps): ROC-AUC {:.4}",
            l.iter().filter(|&&b| !b).count(),
            roc_auc(&s, &l).unwrap_or(f64::NAN)
        );
    }
    Ok(())
}
