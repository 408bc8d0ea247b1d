//! Layer gradients against finite differences, distributions against closed forms, and an MLP that
//! must fit a small regression.

use dfdx::prelude::*;
use farl_models::dist::{self, DiagGaussian, TanhGaussian};
use farl_models::nn::ops::{
    concat_cols, layer_norm_act, repeat_rows, simnorm, slice_cols, sum_cols,
};
use farl_models::nn::{mat, trace, Activation, Adam, AdamConfig, Mat, Mlp, ParamStore};
use rand::{Rng, SeedableRng};

fn rand_mat(store: &ParamStore, rng: &mut impl Rng, r: usize, c: usize) -> Mat {
    mat(
        store.dev(),
        r,
        c,
        (0..r * c).map(|_| rng.gen_range(-1.5..1.5)).collect(),
    )
}

/// Checks d loss / d (every parameter and the input) against central finite differences.
/// `$f` is an expression of `$s` (the store) and `$x` (the input, taped or not) giving a
/// `(rows, cols)` output; the loss is Σ output ⊙ R for a fixed random R.
macro_rules! fd_check {
    ($store:expr, $x:expr, |$s:ident, $x_:ident| $f:expr) => {{
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
        let store: ParamStore = $store;
        let x: Mat = $x;
        let y0 = {
            let $s = &store;
            let $x_ = x.clone();
            $f
        };
        let (r, c) = *y0.shape();
        let weights = rand_mat(&store, &mut rng, r, c);
        let loss_of = |st: &ParamStore, xi: &Mat| -> f64 {
            let $s = st;
            let $x_ = xi.clone();
            let y = $f;
            (y * weights.clone()).sum::<Rank0, _>().array() as f64
        };
        let x_traced = trace(x.clone());
        let y = {
            let $s = &store;
            let $x_ = x_traced;
            $f
        };
        let mut grads = (y * weights.clone()).sum::<Rank0, _>().backward();
        let h = 2e-3f32;
        let mut checked = 0;
        // Input gradient.
        let gx = grads.get(&x).as_vec();
        let xv = x.as_vec();
        for i in (0..xv.len()).step_by(1 + xv.len() / 12) {
            let mut p = xv.clone();
            p[i] += h;
            let lp = loss_of(
                &store,
                &mat(store.dev(), x.shape().0, x.shape().1, p.clone()),
            );
            p[i] -= 2.0 * h;
            let lm = loss_of(&store, &mat(store.dev(), x.shape().0, x.shape().1, p));
            let fd = (lp - lm) / (2.0 * h as f64);
            assert!(
                (gx[i] as f64 - fd).abs() < 2e-2 + 2e-2 * fd.abs(),
                "input[{i}]: {} vs fd {fd}",
                gx[i]
            );
            checked += 1;
        }
        for id in store.ids() {
            let g = store.grad(&mut grads, id).to_vec();
            let v = store.values(id);
            for i in (0..v.len()).step_by(1 + v.len() / 8) {
                let mut st = store.clone();
                let mut p = v.clone();
                p[i] += h;
                st.set_values(id, &p).unwrap();
                let lp = loss_of(&st, &x);
                p[i] -= 2.0 * h;
                st.set_values(id, &p).unwrap();
                let lm = loss_of(&st, &x);
                let fd = (lp - lm) / (2.0 * h as f64);
                assert!(
                    (g[i] as f64 - fd).abs() < 2e-2 + 2e-2 * fd.abs(),
                    "{}[{i}]: {} vs fd {fd}",
                    store.name(id),
                    g[i]
                );
                checked += 1;
            }
        }
        assert!(checked >= 8, "only {checked} coordinates checked");
    }};
}

fn store_with_mlp(ln: bool, act: Activation, simnorm_group: Option<usize>) -> (ParamStore, Mlp) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut store = ParamStore::new();
    let mut b = Mlp::builder(5);
    b = if ln {
        b.hidden_ln(8, act)
    } else {
        b.hidden(8, act)
    };
    b = b.out(8, act).out_gain(1.0);
    if let Some(g) = simnorm_group {
        b = b.simnorm(g);
    }
    let mlp = b.build(&mut store, "m", &mut rng).unwrap();
    // Non-trivial LayerNorm parameters so their gradients are exercised.
    for id in store.ids().collect::<Vec<_>>() {
        if store.name(id).contains(".ln.") || store.name(id).ends_with(".b") {
            let n = store.values(id).len();
            let v: Vec<f32> = (0..n).map(|_| rng.gen_range(0.5..1.5)).collect();
            store.set_values(id, &v).unwrap();
        }
    }
    (store, mlp)
}

#[test]
fn linear_gradients_match_finite_differences_for_every_activation() {
    for act in [
        Activation::Identity,
        Activation::Relu,
        Activation::Tanh,
        Activation::Mish,
        Activation::Sigmoid,
    ] {
        let (store, mlp) = store_with_mlp(false, act, None);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let x = rand_mat(&store, &mut rng, 4, 5);
        eprintln!("checking {act:?}");
        fd_check!(store, x, |s, x| mlp.forward(s, x));
    }
}

#[test]
fn layer_norm_and_simnorm_gradients_match_finite_differences() {
    for act in [Activation::Mish, Activation::Identity] {
        let (store, mlp) = store_with_mlp(true, act, Some(4));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let x = rand_mat(&store, &mut rng, 3, 5);
        fd_check!(store, x, |s, x| mlp.forward(s, x));
    }
    // The ops directly, with parameters passed from the store.
    let mut store = ParamStore::new();
    let bias = store.add("bias", 1, 6, vec![0.2, -0.1, 0.4, 0.0, -0.3, 0.1]);
    let g = store.add("g", 1, 6, vec![0.7, 1.2, 0.9, 1.1, 1.3, 0.8]);
    let b = store.add("b", 1, 6, vec![0.1, -0.2, 0.3, 0.0, 0.05, -0.1]);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let x = rand_mat(&store, &mut rng, 3, 6);
    fd_check!(store, x, |s, x| simnorm(
        layer_norm_act(x, s.get(bias), s.get(g), s.get(b), 1e-5, Activation::Tanh),
        3
    ));
}

#[test]
fn shape_ops_gradients_match_finite_differences() {
    let mut store = ParamStore::new();
    let p = store.add("p", 1, 3, vec![0.3, -0.7, 1.1]);
    let other = store.add("other", 4, 2, vec![0.5; 8]);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let x = rand_mat(&store, &mut rng, 4, 5);
    fd_check!(store, x, |s, x| {
        let left = slice_cols(x.with_empty_tape(), 1, 4).tanh();
        let cat = concat_cols(left, s.get(other).clone());
        let rep = repeat_rows(x.with_empty_tape(), s.get(p));
        let both = concat_cols(cat, rep);
        let summed = sum_cols(x.square());
        concat_cols(both * 1.0, summed)
    });
}

#[test]
fn gaussian_log_probs_match_closed_forms() {
    let dev: Cpu = Default::default();
    let (mean, log_std, a) = ([0.3f32, -0.5], [-0.2f32, -1.0], [0.1f32, 0.2]);
    // Closed form in f64.
    let mut closed = 0.0f64;
    for i in 0..2 {
        let s = (log_std[i] as f64).exp();
        let z = (a[i] - mean[i]) as f64 / s;
        closed += -0.5 * z * z - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
    }
    assert!((dist::gaussian_log_prob(&mean, &log_std, &a) as f64 - closed).abs() < 1e-5);
    let m = mat(&dev, 1, 2, mean.to_vec());
    let ls = mat(&dev, 1, 2, log_std.to_vec());
    let at = mat(&dev, 1, 2, a.to_vec());
    let d = DiagGaussian {
        mean: trace(m.clone()),
        log_std: ls.clone().retaped(),
    };
    let lp = d.log_prob(&at).as_vec()[0] as f64;
    assert!((lp - closed).abs() < 1e-5, "{lp} vs {closed}");
    let ent = DiagGaussian {
        mean: m.clone(),
        log_std: ls.clone(),
    }
    .entropy()
    .as_vec()[0] as f64;
    let closed_ent: f64 = log_std
        .iter()
        .map(|&l| l as f64 + 0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln())
        .sum();
    assert!((ent - closed_ent).abs() < 1e-5);

    // tanh-Gaussian: density of a = tanh(u) is N(u) / Π (1 − a²).
    let ta = [0.4f32, -0.9];
    let u: Vec<f64> = ta.iter().map(|&x| (x as f64).atanh()).collect();
    let mut closed_t = 0.0;
    for i in 0..2 {
        let s = (log_std[i] as f64).exp();
        let z = (u[i] - mean[i] as f64) / s;
        closed_t += -0.5 * z * z - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        closed_t -= (1.0 - (ta[i] as f64).powi(2)).ln();
    }
    let plain = dist::tanh_gaussian_log_prob(&mean, &log_std, &ta) as f64;
    assert!((plain - closed_t).abs() < 1e-4, "{plain} vs {closed_t}");
    let tt = mat(&dev, 1, 2, ta.to_vec());
    let lp_t = TanhGaussian {
        mean: m.clone(),
        log_std: ls.clone(),
    }
    .log_prob(&tt)
    .as_vec()[0] as f64;
    assert!((lp_t - closed_t).abs() < 1e-4, "{lp_t} vs {closed_t}");
    // rsample: the returned log-prob equals the density of the returned action.
    let eps = mat(&dev, 1, 2, vec![0.7, -1.3]);
    let (act, lp_r) = TanhGaussian {
        mean: m,
        log_std: ls,
    }
    .rsample(&eps);
    let act = act.as_vec();
    let re = dist::tanh_gaussian_log_prob(&mean, &log_std, &act);
    assert!(
        (lp_r.as_vec()[0] - re).abs() < 1e-3,
        "{} vs {re}",
        lp_r.as_vec()[0]
    );
}

#[test]
fn tanh_gaussian_rsample_gradients_match_finite_differences() {
    let mut store = ParamStore::new();
    let ls = store.add("log_std", 1, 2, vec![-0.3, -0.8]);
    let dev = store.dev().clone();
    let eps = mat(&dev, 3, 2, vec![0.2, -0.4, 1.1, 0.3, -0.9, 0.5]);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
    let x = rand_mat(&store, &mut rng, 3, 2);
    fd_check!(store, x, |s, x| {
        let log_std = repeat_rows(x.with_empty_tape(), s.get(ls));
        let (a, lp) = TanhGaussian { mean: x, log_std }.rsample(&eps);
        concat_cols(a, lp)
    });
}

#[test]
fn mlp_fits_a_small_regression() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut store = ParamStore::new();
    let mlp = Mlp::builder(1)
        .hidden(64, Activation::Tanh)
        .hidden(64, Activation::Mish)
        .out(1, Activation::Identity)
        .out_gain(1.0)
        .build(&mut store, "f", &mut rng)
        .unwrap();
    let mut adam = Adam::new(AdamConfig::default().lr(3e-3).clip(10.0));
    let dev = store.dev().clone();
    let f = |x: f32| (2.0 * x).sin() + 0.3 * x;
    let mut last = f32::MAX;
    for step in 0..1500 {
        let xs: Vec<f32> = (0..128).map(|_| rng.gen_range(-2.0..2.0)).collect();
        let ys: Vec<f32> = xs.iter().map(|&x| f(x)).collect();
        let pred = mlp.forward(&store, trace(mat(&dev, 128, 1, xs)));
        let loss = (pred - mat(&dev, 128, 1, ys)).square().mean();
        if step >= 1400 {
            last = last.min(loss.array());
        }
        let mut grads = loss.backward();
        adam.step(&mut store, &mut grads);
    }
    assert!(last < 5e-3, "regression MSE {last}");
}

#[test]
fn tanh_gaussian_entropy_estimate_matches_sampled_log_probs() {
    // E[−log π(a)] over many samples equals the Monte-Carlo entropy estimate.
    let dev: Cpu = Default::default();
    let (mean, log_std) = ([0.4f32, -0.3], [-0.5f32, 0.2]);
    let mut rng = farl_core::rng::rng_from_seed(3);
    let n = 20000;
    let eps = dist::standard_normal(&dev, n, 2, &mut rng);
    let m = mat(&dev, n, 2, mean.repeat(n));
    let ls = mat(&dev, n, 2, log_std.repeat(n));
    let ent = TanhGaussian {
        mean: m,
        log_std: ls,
    }
    .entropy_mc(&eps)
    .as_vec();
    let ent_mean = ent.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
    let mut a = [0.0f32; 2];
    let mut neg_logp = 0.0f64;
    for _ in 0..n {
        dist::tanh_gaussian_sample(&mean, &log_std, &mut rng, &mut a);
        neg_logp -= dist::tanh_gaussian_log_prob(&mean, &log_std, &a) as f64;
    }
    neg_logp /= n as f64;
    assert!(
        (ent_mean - neg_logp).abs() < 0.03,
        "entropy {ent_mean} vs E[-log p] {neg_logp}"
    );
    // And it is below the unsquashed Gaussian's entropy (tanh contracts).
    assert!(ent_mean < dist::gaussian_entropy(&log_std) as f64);
}
