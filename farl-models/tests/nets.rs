//! Networks: the policy's fast path agrees with its tape forward pass, is deterministic per seed,
//! and trains; value/Q nets shape-check their inputs.

use dfdx::prelude::*;
use farl_core::{ActMode, ObsNormalizer, Policy};
use farl_models::nets::StdMode;
use farl_models::nn::{mat, trace, Adam, AdamConfig};
use farl_models::{
    GaussianPolicy, GaussianPolicyConfig, QNet, QNetConfig, QSafeNet, ValueNet, ValueNetConfig,
};
use ndarray::Array2;
use rand::Rng;

fn obs_batch(rows: usize, dim: usize, seed: u64) -> Array2<f32> {
    let mut rng = farl_core::rng::rng_from_seed(seed);
    Array2::from_shape_fn((rows, dim), |_| rng.gen_range(-1.0..1.0))
}

#[test]
fn policy_fast_path_matches_tape_forward_and_log_prob() {
    for mode in [StdMode::StateDependent, StdMode::Parameter] {
        let norm = ObsNormalizer {
            mean: vec![0.1; 6],
            std: vec![2.0; 6],
        };
        let cfg = GaussianPolicyConfig::new(6, 3)
            .hidden(&[32, 32])
            .std_mode(mode)
            .normalizer(norm);
        let pi = GaussianPolicy::new(cfg, 5);
        let obs = obs_batch(4, 6, 1);
        let mut fast = Array2::zeros((4, 3));
        let mut rng = farl_core::rng::rng_from_seed(0);
        pi.act_batch(obs.view(), ActMode::Mean, &mut rng, fast.view_mut())
            .unwrap();
        let d = pi.dist(pi.obs_tensor(obs.view()).unwrap());
        let mean = d.mean.as_vec();
        for (a, b) in fast.iter().zip(&mean) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        // log_prob of the trait equals the differentiable one.
        let row: Vec<f32> = obs.row(0).to_vec();
        let act = [0.1f32, -0.2, 0.3];
        let lp = pi.log_prob(&row, &act).unwrap();
        let t = pi.obs_tensor(obs.slice(ndarray::s![0..1, ..])).unwrap();
        let lp2 = pi
            .dist(t)
            .log_prob(&mat(pi.dev(), 1, 3, act.to_vec()))
            .as_vec()[0];
        assert!((lp - lp2).abs() < 1e-4, "{lp} vs {lp2}");
        // Sampling is reproducible from the seed and differs from the mean.
        let mut a1 = Array2::zeros((4, 3));
        let mut a2 = Array2::zeros((4, 3));
        pi.act_batch(
            obs.view(),
            ActMode::Sample,
            &mut farl_core::rng::rng_from_seed(9),
            a1.view_mut(),
        )
        .unwrap();
        pi.act_batch(
            obs.view(),
            ActMode::Sample,
            &mut farl_core::rng::rng_from_seed(9),
            a2.view_mut(),
        )
        .unwrap();
        assert_eq!(a1, a2);
        assert!(a1
            .iter()
            .zip(fast.iter())
            .any(|(a, b)| (a - b).abs() > 1e-3));
    }
}

#[test]
fn policy_rejects_bad_input() {
    let pi = GaussianPolicy::new(GaussianPolicyConfig::new(4, 2).hidden(&[8]), 0);
    let mut out = [0.0f32; 2];
    let mut rng = farl_core::rng::rng_from_seed(0);
    let e = pi
        .act(&[0.0; 3], ActMode::Mean, &mut rng, &mut out)
        .unwrap_err()
        .to_string();
    assert!(e.contains("expected 4, got 3"), "{e}");
    let e = pi
        .act(
            &[0.0, f32::NAN, 0.0, 0.0],
            ActMode::Mean,
            &mut rng,
            &mut out,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("non-finite") && e.contains("index 1"), "{e}");
}

#[test]
fn behaviour_cloning_raises_log_likelihood_and_refreshes_fast_copy() {
    let mut pi = GaussianPolicy::new(GaussianPolicyConfig::new(3, 2).hidden(&[64, 64]), 1);
    let mut adam = Adam::new(AdamConfig::default().lr(1e-3).clip(1.0));
    let obs = obs_batch(64, 3, 2);
    // Target actions: a smooth function of the observation inside (−1, 1).
    let acts = Array2::from_shape_fn((64, 2), |(r, c)| {
        0.6 * (obs[(r, c)] + 0.5 * obs[(r, 2)]).tanh()
    });
    let dev = pi.dev().clone();
    let at = mat(&dev, 64, 2, acts.iter().copied().collect());
    let mut first = None;
    let mut last = 0.0;
    for _ in 0..300 {
        let x = trace(pi.obs_tensor(obs.view()).unwrap());
        let loss = -pi.dist(x).log_prob(&at).mean();
        last = loss.array();
        first.get_or_insert(last);
        let mut g = loss.backward();
        adam.step(pi.store_mut(), &mut g);
    }
    assert!(
        last < first.unwrap() - 1.0,
        "NLL {} -> {last}",
        first.unwrap()
    );
    let mut fast = Array2::zeros((64, 2));
    pi.mean_actions(obs.view(), fast.view_mut()).unwrap();
    let err = (&fast - &acts).mapv(f32::abs).mean().unwrap();
    assert!(
        err < 0.1,
        "mean abs error of the fast path after training: {err}"
    );
}

#[test]
fn value_and_q_nets_predict_consistently() {
    let v = ValueNet::new(ValueNetConfig::new(5).hidden(&[16]), 3).unwrap();
    let obs = obs_batch(3, 5, 4);
    let fast = v.predict(obs.view()).unwrap();
    let slow = v.forward(v.obs_tensor(obs.view()).unwrap()).as_vec();
    for (a, b) in fast.iter().zip(&slow) {
        assert!((a - b).abs() < 1e-5);
    }
    let q = QNet::new(QNetConfig::new(5, 2).hidden(&[16, 16]).members(3), 4).unwrap();
    let acts = obs_batch(3, 2, 5);
    let all = q.predict_all(obs.view(), acts.view()).unwrap();
    assert_eq!(all.len(), 3);
    assert_ne!(all[0], all[1], "members are initialised independently");
    let outs = q.forward_all(q.input_tensor(obs.view(), acts.view()).unwrap());
    for (m, o) in outs.iter().enumerate() {
        for (a, b) in all[m].iter().zip(o.as_vec()) {
            assert!((a - b).abs() < 1e-5);
        }
    }
    let e = q
        .predict_all(obs.view(), obs.view())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("Q actions") && e.contains("expected 2, got 5"),
        "{e}"
    );
    let qs = QSafeNet::new(QSafeNet::config(5, 2), 1).unwrap();
    let r = qs.risk(obs.view(), acts.view()).unwrap();
    assert!(r.iter().all(|&p| (0.0..=1.0).contains(&p)));
}
