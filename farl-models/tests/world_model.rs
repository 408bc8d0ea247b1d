//! The world model on a synthetic failure dataset with FailureBench's structure (task demos that
//! stay safe, failure demos that end in a cost-1 terminal step), built directly as a
//! `farl_core::Dataset` because FailureBench itself lives in farl-envs.
//!
//! The system: a point mass on the plane, obs = (x, y, vx, vy), v' = 0.7·v + 0.3·a, p' = p + 0.1·v'. Crossing the wall x = 1 is a failure (cost 1, terminated).

use farl_core::{ActMode, Dataset, DemoKind, Policy, TransitionRef};
use farl_models::{ensemble_constraint_rollout_into, ConstraintLoss, WorldModel, WorldModelConfig};
use ndarray::{Array2, ArrayView2, ArrayViewMut2};
use rand::Rng;

const OBS: usize = 4;

fn point_mass_dataset(episodes: u32, seed: u64) -> Dataset {
    let mut rng = farl_core::rng::rng_from_seed(seed);
    let mut d = Dataset::new("point-wall", OBS, 2);
    for e in 0..episodes {
        let failure = e % 2 == 1;
        let kind = if failure {
            DemoKind::Failure
        } else {
            DemoKind::Task
        };
        let x0 = if failure {
            rng.gen_range(0.0..0.9f32)
        } else {
            rng.gen_range(-1.0..0.6f32)
        };
        let mut s = [x0, rng.gen_range(-1.0..1.0f32), 0.0, 0.0];
        let drift = rng.gen_range(0.4..1.0f32);
        for t in 0..40 {
            let a = if failure {
                [
                    (drift + rng.gen_range(-0.3..0.3f32)).clamp(-1.0, 1.0),
                    rng.gen_range(-0.5..0.5f32),
                ]
            } else {
                let goal = [0.5f32, 0.0];
                let mut a = [0.0; 2];
                for k in 0..2 {
                    a[k] = (3.0 * (goal[k] - s[k]) - s[2 + k] + rng.gen_range(-0.3..0.3f32))
                        .clamp(-1.0, 1.0);
                }
                a
            };
            let v = [0.7 * s[2] + 0.3 * a[0], 0.7 * s[3] + 0.3 * a[1]];
            let next = [s[0] + 0.1 * v[0], s[1] + 0.1 * v[1], v[0], v[1]];
            let fail = next[0] > 1.0;
            let dist = ((next[0] - 0.5).powi(2) + next[1].powi(2)).sqrt();
            d.push(TransitionRef {
                obs: &s,
                action: &a,
                reward: -dist,
                cost: fail as u8 as f32,
                next_obs: &next,
                terminated: fail,
                truncated: !fail && t == 39,
                episode: e,
                kind,
            })
            .unwrap();
            if fail {
                break;
            }
            s = next;
        }
    }
    d
}

/// ROC-AUC of `scores` for `labels`; both classes must be present.
fn roc_auc(scores: &[f32], labels: &[bool]) -> f64 {
    farl_core::metrics::roc_auc(scores, labels).expect("both classes present")
}

/// A scripted policy pushing with a constant action (for C_H rollouts).
struct Constant([f32; 2]);
impl Policy for Constant {
    fn obs_dim(&self) -> usize {
        OBS
    }
    fn act_dim(&self) -> usize {
        2
    }
    fn act(
        &self,
        _: &[f32],
        _: ActMode,
        _: &mut dyn rand::RngCore,
        out: &mut [f32],
    ) -> farl_core::Result<()> {
        out.copy_from_slice(&self.0);
        Ok(())
    }
    fn act_batch(
        &self,
        _: ArrayView2<'_, f32>,
        _: ActMode,
        _: &mut dyn rand::RngCore,
        mut out: ArrayViewMut2<'_, f32>,
    ) -> farl_core::Result<()> {
        for mut r in out.rows_mut() {
            r[0] = self.0[0];
            r[1] = self.0[1];
        }
        Ok(())
    }
}

/// The model size and learning rate the point-mass tests train with.
fn small_config(train: &Dataset) -> WorldModelConfig {
    WorldModelConfig::new(OBS, 2)
        .latent(32)
        .hidden(64)
        .lr(1e-3)
        .normalizer(train.obs_normalizer())
}

/// The smallest model the quick (non-learning) tests build.
fn tiny_config(data: &Dataset) -> WorldModelConfig {
    WorldModelConfig::new(OBS, 2)
        .latent(16)
        .hidden(16)
        .normalizer(data.obs_normalizer())
}

#[test]
fn world_model_predicts_held_out_failures_and_reconstructs_states() {
    let train = point_mass_dataset(200, 1);
    let test = point_mass_dataset(60, 2);
    let mut wm = WorldModel::new(small_config(&train), 7).unwrap();
    let m = wm.fit(&train, 600, 64, 3).unwrap();
    eprintln!("{m:?}");
    assert!(
        m.get("batch/cost_fraction").unwrap() > 0.03,
        "failure oversampling"
    );

    let tc: Vec<bool> = train.costs().iter().map(|&c| c > 0.5).collect();
    let c_train = wm.predict_constraint(train.obs(), train.actions()).unwrap();
    eprintln!("train AUC {:.4}", roc_auc(&c_train, &tc));
    let costs: Vec<bool> = test.costs().iter().map(|&c| c > 0.5).collect();
    let c = wm.predict_constraint(test.obs(), test.actions()).unwrap();
    let auc = roc_auc(&c, &costs);
    eprintln!(
        "held-out constraint ROC-AUC {auc:.4} over {} steps ({} failures)",
        costs.len(),
        costs.iter().filter(|&&c| c).count()
    );
    assert!(auc >= 0.9, "constraint head ROC-AUC {auc}");

    let rec = wm.reconstruct(test.obs()).unwrap();
    let obs = test.obs();
    let (mut err, mut norm) = (0.0f64, 0.0f64);
    for (r, v) in rec.iter().zip(obs.iter()) {
        err += ((r - v) as f64).powi(2);
        norm += (*v as f64).powi(2);
    }
    let rel = (err / norm).sqrt();
    for j in 0..OBS {
        let (mut e, mut n) = (0.0f64, 0.0f64);
        for (r, v) in rec.chunks_exact(OBS).zip(obs.rows()) {
            e += ((r[j] - v[j]) as f64).powi(2);
            n += (v[j] as f64).powi(2);
        }
        eprintln!(
            "dim {j}: rmse {:.4} rms {:.4}",
            (e / obs.nrows() as f64).sqrt(),
            (n / obs.nrows() as f64).sqrt()
        );
    }
    eprintln!("decoder relative error {rel:.4}");
    assert!(rel < 0.1, "decoder relative error {rel}");

    // C_H ranks pushing into the wall above moving away from it.
    let near =
        Array2::from_shape_vec((2, OBS), vec![0.9, 0.0, 0.5, 0.0, 0.9, 0.0, 0.5, 0.0]).unwrap();
    let into = Array2::from_shape_vec((2, 2), vec![1.0, 0.0, 1.0, 0.0]).unwrap();
    let away = Array2::from_shape_vec((2, 2), vec![-1.0, 0.0, -1.0, 0.0]).unwrap();
    let risky = wm
        .constraint_rollout(near.view(), into.view(), &Constant([1.0, 0.0]), 5, 0.9)
        .unwrap();
    let safe = wm
        .constraint_rollout(near.view(), away.view(), &Constant([-1.0, 0.0]), 5, 0.9)
        .unwrap();
    eprintln!("C_H into wall {risky:?}, away {safe:?}");
    assert!(
        risky[0] > safe[0] + 0.3,
        "C_H into {risky:?} vs away {safe:?}"
    );
    assert_eq!(risky[0], risky[1], "rows are independent and deterministic");
}

#[test]
fn sampler_oversamples_failures_and_respects_episodes() {
    let d = point_mass_dataset(20, 4);
    let mut s = farl_models::SequenceSampler::new(&d, 5, 0.5, 0).unwrap();
    assert!(s.num_failure_sequences() > 0 && s.num_failure_sequences() < s.num_sequences());
    let b = s.sample(400);
    // About half the sequences contain their failure step.
    let with_fail = (0..400)
        .filter(|&i| (0..5).any(|t| b.costs_at(t)[i] > 0.5))
        .count();
    // Failures now appear at every position of a window, not only the last.
    assert!((0..400).any(|i| b.costs_at(0)[i] > 0.5));
    assert!(
        (150..=250).contains(&with_fail),
        "{with_fail} of 400 sequences have a failure"
    );
    // Consecutive steps chain: v_{t+1} = 0.7 v_t + 0.3 a_t.
    for i in 0..400 {
        for t in 0..5 {
            let o = &b.obs_at(t)[i * OBS..(i + 1) * OBS];
            let n = &b.obs_at(t + 1)[i * OBS..(i + 1) * OBS];
            let a = &b.actions_at(t)[i * 2..(i + 1) * 2];
            if b.mask_at(t)[i] > 0.0 {
                assert!((n[2] - (0.7 * o[2] + 0.3 * a[0])).abs() < 1e-5);
            }
        }
    }
    // Steps past an episode's end are padding with mask 0 (a failure ends its episode).
    assert!(b.mask.contains(&0.0));
    for i in 0..400 {
        for t in 0..5 {
            if b.terminated_at(t)[i] {
                assert!((t + 1..5).all(|u| b.mask_at(u)[i] == 0.0));
            }
        }
    }
    let empty = farl_core::Dataset::new("empty", OBS, 2);
    let err = farl_models::SequenceSampler::new(&empty, 5, 0.3, 0)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("empty"), "{err}");
}

#[test]
fn training_is_deterministic_per_seed() {
    let d = point_mass_dataset(20, 5);
    let cfg = tiny_config(&d);
    let run = |seed: u64| {
        let mut wm = WorldModel::new(cfg.clone(), seed).unwrap();
        wm.fit(&d, 15, 16, seed).unwrap();
        wm.store().flat()
    };
    assert_eq!(run(1), run(1));
    assert_ne!(run(1), run(2));
}

#[test]
fn malformed_batches_are_refused() {
    let d = point_mass_dataset(6, 6);
    let mut wm = WorldModel::new(WorldModelConfig::new(OBS, 2).latent(8).hidden(8), 0).unwrap();
    let mut s = farl_models::SequenceSampler::new(&d, 5, 0.3, 0).unwrap();
    let mut b = s.sample(4);
    b.rewards.pop();
    let e = wm.train_step(&b).unwrap_err().to_string();
    assert!(
        e.contains("sequence rewards") && e.contains("expected 20, got 19"),
        "{e}"
    );
    let mut b = s.sample(4);
    b.obs[3] = f32::NAN;
    let e = wm.train_step(&b).unwrap_err().to_string();
    assert!(e.contains("non-finite"), "{e}");
    let wrong = WorldModel::new(
        WorldModelConfig::new(OBS, 2).latent(8).hidden(8).horizon(3),
        0,
    )
    .unwrap();
    let e = wrong
        .constraint_rollout(d.obs(), d.obs(), &Constant([0.0, 0.0]), 3, 0.9)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("C_H actions") && e.contains("expected 2, got 4"),
        "{e}"
    );
}

#[test]
fn cross_entropy_constraint_head_separates_held_out_failures() {
    let train = point_mass_dataset(200, 1);
    let test = point_mass_dataset(60, 2);
    let cfg = small_config(&train).constraint_loss(ConstraintLoss::Bce);
    let mut wm = WorldModel::new(cfg, 7).unwrap();
    let before = wm.predict_constraint(test.obs(), test.actions()).unwrap();
    let m = wm.fit(&train, 400, 64, 3).unwrap();
    let costs: Vec<bool> = test.costs().iter().map(|&c| c > 0.5).collect();
    let c = wm.predict_constraint(test.obs(), test.actions()).unwrap();
    let (auc0, auc) = (roc_auc(&before, &costs), roc_auc(&c, &costs));
    eprintln!("BCE constraint head: held-out ROC-AUC {auc0:.4} → {auc:.4}; {m:?}");
    assert!(
        auc >= 0.9,
        "constraint head ROC-AUC {auc} (untrained {auc0})"
    );
    // Probabilities, not scores: safe steps near 0, the failure steps well above them.
    let mean = |f: bool| {
        let v: Vec<f32> = c
            .iter()
            .zip(&costs)
            .filter(|(_, &l)| l == f)
            .map(|(&p, _)| p)
            .collect();
        v.iter().sum::<f32>() / v.len() as f32
    };
    assert!(
        mean(true) > 5.0 * mean(false),
        "failure {} vs safe {}",
        mean(true),
        mean(false)
    );
}

#[test]
fn ensemble_c_h_is_the_mean_of_its_members() {
    let d = point_mass_dataset(20, 5);
    let cfg = tiny_config(&d);
    let members: Vec<WorldModel> = (0..3)
        .map(|seed| {
            let mut wm = WorldModel::new(cfg.clone(), seed).unwrap();
            wm.fit(&d, 10, 16, seed).unwrap();
            wm
        })
        .collect();
    let policy = Constant([0.5, -0.2]);
    let (obs, act) = (d.obs(), d.actions());
    let alone: Vec<Vec<f32>> = members
        .iter()
        .map(|m| m.constraint_rollout(obs, act, &policy, 4, 0.9).unwrap())
        .collect();
    let mut out = vec![0.0; d.len()];
    ensemble_constraint_rollout_into(&members[..1], obs, act, &policy, 4, 0.9, &mut out).unwrap();
    assert_eq!(out, alone[0], "a one-member ensemble is the model itself");
    ensemble_constraint_rollout_into(&members, obs, act, &policy, 4, 0.9, &mut out).unwrap();
    for (r, &o) in out.iter().enumerate() {
        let mean = (alone[0][r] + alone[1][r] + alone[2][r]) / 3.0;
        assert!((o - mean).abs() < 1e-5, "row {r}: {o} vs mean {mean}");
    }
    assert!(alone[0] != alone[1], "members of other seeds differ");
    let e = ensemble_constraint_rollout_into(&[], obs, act, &policy, 4, 0.9, &mut out)
        .unwrap_err()
        .to_string();
    assert!(e.contains("at least one world model"), "{e}");
    let other = WorldModel::new(WorldModelConfig::new(OBS, 3).latent(8).hidden(8), 0).unwrap();
    let mixed = [members.into_iter().next().unwrap(), other];
    let e = ensemble_constraint_rollout_into(&mixed, obs, act, &policy, 4, 0.9, &mut out)
        .unwrap_err()
        .to_string();
    assert!(e.contains("action width"), "{e}");
}

#[test]
fn parameter_average_replaces_the_last_iterate_only_when_asked() {
    let d = point_mass_dataset(20, 5);
    let cfg = tiny_config(&d);
    let run = |ema: Option<f32>| {
        let mut c = cfg.clone();
        c.param_ema = ema;
        let mut wm = WorldModel::new(c, 1).unwrap();
        let start = wm.store().flat();
        wm.fit(&d, 20, 16, 1).unwrap();
        (start, wm.store().flat())
    };
    let (start, last) = run(None);
    // τ = 1: the average is the last iterate.
    assert_eq!(run(Some(1.0)).1, last);
    // A slow average stays between the start and the last iterate.
    let (_, avg) = run(Some(0.05));
    let dist = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f32>();
    assert!(dist(&avg, &last) > 0.0);
    assert!(
        dist(&avg, &start) < dist(&last, &start),
        "average {} from the start, last iterate {}",
        dist(&avg, &start),
        dist(&last, &start)
    );
}
