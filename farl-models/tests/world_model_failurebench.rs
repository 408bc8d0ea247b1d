//! The world model on real FailureBench failure demonstrations: trained
//! with a tiny budget on failure demos of the noisy scripted expert, it must rank the cost-1
//! steps of *held-out* episodes (collected with another seed) above the safe ones
//! (constraint-head ROC-AUC ≥ 0.9) and reconstruct their observations (relative error < 10%).

use std::time::Instant;

use farl_core::Dataset;
use farl_envs::demos::{collect_failure_demos, DemoConfig};
use farl_envs::{scripted, Task};
use farl_models::{WorldModel, WorldModelConfig};

/// ROC-AUC of `scores` for `labels`; both classes must be present.
fn roc_auc(scores: &[f32], labels: &[bool]) -> f64 {
    farl_core::metrics::roc_auc(scores, labels).expect("both classes present")
}

fn failure_data(task: Task, transitions: usize, seed: u64) -> Dataset {
    let expert = scripted::expert(task);
    collect_failure_demos(
        task,
        expert.as_ref(),
        transitions,
        seed,
        &DemoConfig::default(),
    )
    .unwrap()
}

/// Trains on `task`'s failure demos and returns (held-out AUC, decoder relative error).
fn check_task(task: Task, transitions: usize, steps: usize) -> (f64, f64) {
    let t0 = Instant::now();
    let train = failure_data(task, 3 * transitions, 11);
    // Held-out episodes: another collection seed, so none of its episodes was trained on.
    let test = failure_data(task, transitions, 12);
    let t_collect = t0.elapsed();
    let (st, sv) = (train.stats(), test.stats());
    eprintln!(
        "{}: train {} transitions / {} episodes ({} failing), held-out {} / {} ({} failing), collected in {:.1?}",
        task.name(),
        st.transitions,
        st.episodes,
        st.failure_episodes,
        sv.transitions,
        sv.episodes,
        sv.failure_episodes,
        t_collect
    );
    assert!(st.failure_episodes > 0 && sv.failure_episodes > 0);

    // Smaller than the default 128/256 so the test trains in seconds on 2 loaded cores.
    let cfg = WorldModelConfig::new(train.obs_dim(), train.act_dim())
        .latent(64)
        .hidden(128)
        .lr(1e-3)
        .normalizer(train.obs_normalizer());
    let mut wm = WorldModel::new(cfg, 5).unwrap();
    let t1 = Instant::now();
    let m = wm.fit(&train, steps, 64, 3).unwrap();
    eprintln!(
        "{}: trained {steps} steps in {:.1?}; {m:?}",
        task.name(),
        t1.elapsed()
    );

    let labels: Vec<bool> = test.costs().iter().map(|&c| c > 0.5).collect();
    let c = wm.predict_constraint(test.obs(), test.actions()).unwrap();
    let auc = roc_auc(&c, &labels);
    eprintln!(
        "{}: held-out constraint ROC-AUC {auc:.4} over {} steps ({} cost-1)",
        task.name(),
        labels.len(),
        labels.iter().filter(|&&l| l).count()
    );

    let rec = wm.reconstruct(test.obs()).unwrap();
    let (mut err, mut norm) = (0.0f64, 0.0f64);
    for (r, v) in rec.iter().zip(test.obs().iter()) {
        err += ((r - v) as f64).powi(2);
        norm += (*v as f64).powi(2);
    }
    let rel = (err / norm).sqrt();
    eprintln!("{}: held-out decoder relative error {rel:.4}", task.name());
    (auc, rel)
}

#[test]
fn world_model_predicts_held_out_failurebench_failures() {
    // One task keeps the test under a minute on 2 cores; fragile-push-wall, measured by hand with
    // the same budget, reaches 0.90-0.91 with its slower (contact-heavy) collection.
    let task = Task::BoundedPush;
    let (auc, rel) = check_task(task, 10_000, 1000);
    assert!(
        auc >= 0.9,
        "{}: held-out constraint ROC-AUC {auc:.4} < 0.9",
        task.name()
    );
    assert!(
        rel < 0.1,
        "{}: held-out decoder relative error {rel:.4} ≥ 0.1",
        task.name()
    );
}
