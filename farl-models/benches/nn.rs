//! `cargo bench -p farl-models`: training-step and inference timings for the shapes farl uses
//! (obs 39, act 4; policy 39-256-256; world model latent 128, MLPs 256, H = 5). Prints numbers;
//! target times and PyTorch CPU figures are printed alongside for comparison. Set
//! `RAYON_NUM_THREADS=1` for the single-thread figures.

use std::time::Instant;

use dfdx::prelude::*;
use farl_core::{ActMode, Policy};
use farl_models::nets::StdMode;
use farl_models::nn::{mat, trace, Activation, Adam, AdamConfig, Mlp, ParamStore};
use farl_models::{
    GaussianPolicy, GaussianPolicyConfig, SequenceBatch, WorldModel, WorldModelConfig,
};
use ndarray::Array2;
use rand::Rng;

const OBS: usize = 39;
const ACT: usize = 4;

/// User+system CPU seconds of this process (from /proc; 10 ms ticks), so timings stay meaningful
/// on a machine shared with other jobs.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

/// Seconds per call of `f`: (wall, CPU). Runs a warm-up (≥ 0.2 s of CPU), then at least `min_calls` calls and
/// at least 0.5 s of CPU time.
fn time<F: FnMut()>(mut f: F, min_calls: usize, _reps: usize) -> (f64, f64) {
    // Warm up for 0.2 s of CPU: the first large allocations page-fault and glibc adapts its
    // mmap threshold, which made whichever section ran first look 1.5–2× slower.
    let c0 = cpu_seconds();
    let mut warm = 0;
    while warm < min_calls.clamp(1, 3) || cpu_seconds() - c0 < 0.2 {
        f();
        warm += 1;
    }
    let (w0, c0) = (Instant::now(), cpu_seconds());
    let mut n = 0;
    while n < min_calls || cpu_seconds() - c0 < 0.5 {
        f();
        n += 1;
    }
    (
        w0.elapsed().as_secs_f64() / n as f64,
        (cpu_seconds() - c0) / n as f64,
    )
}

fn rand_vec(rng: &mut impl Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect()
}

fn mlp_step(act: Activation, batch: usize, rng: &mut farl_core::rng::FarlRng) -> (f64, f64) {
    let mut store = ParamStore::new();
    let mlp = Mlp::builder(OBS)
        .hidden(256, act)
        .hidden(256, act)
        .out(8, Activation::Identity)
        .build(&mut store, "m", rng)
        .expect("a valid MLP");
    let mut adam = Adam::new(AdamConfig::default().clip(0.5));
    let dev = store.dev().clone();
    let x = mat(&dev, batch, OBS, rand_vec(rng, batch * OBS));
    let y = mat(&dev, batch, 8, rand_vec(rng, batch * 8));
    let inner = if batch > 1000 { 5 } else { 40 };
    time(
        || {
            let loss = (mlp.forward(&store, trace(x.clone())) - y.clone())
                .square()
                .mean();
            let mut g = loss.backward();
            adam.step(&mut store, &mut g);
        },
        inner,
        7,
    )
}

fn ppo_step(
    pi: &mut GaussianPolicy,
    batch: usize,
    rng: &mut farl_core::rng::FarlRng,
) -> (f64, f64) {
    let mut adam = Adam::new(AdamConfig::default().lr(2e-5).clip(0.5));
    let dev = pi.dev().clone();
    let obs = Array2::from_shape_vec((batch, OBS), rand_vec(rng, batch * OBS)).unwrap();
    let x = pi.obs_tensor(obs.view()).unwrap();
    let a = mat(&dev, batch, ACT, rand_vec(rng, batch * ACT));
    let old = mat(&dev, batch, 1, vec![-3.0; batch]);
    let adv = mat(&dev, batch, 1, rand_vec(rng, batch));
    let inner = if batch > 1000 { 5 } else { 40 };
    time(
        || {
            let (logp, ent) = pi.dist(trace(x.clone())).log_prob_and_entropy(&a);
            let ratio = (logp - old.clone()).exp();
            let s1 = ratio.with_empty_tape() * adv.clone();
            let s2 = ratio.clamp(0.8, 1.2) * adv.clone();
            let loss = -s1.minimum(s2).mean() - ent.mean() * 0.01;
            let mut g = loss.backward();
            adam.step(pi.store_mut(), &mut g);
        },
        inner,
        7,
    )
}

/// Times the packed GEMM `(m × k) · (k × n)` on random values: the (wall, CPU) seconds per call
/// and the GFLOP/s the CPU time gives.
fn gemm_rate(rng: &mut impl Rng, m: usize, k: usize, n: usize) -> ((f64, f64), f64) {
    let x = rand_vec(rng, m * k);
    let w = farl_models::nn::gemm::PackedMatrix::pack(&rand_vec(rng, k * n), k, n);
    let mut y = vec![0.0; m * n];
    let t = time(
        || farl_models::nn::gemm::matmul_packed(&x, m, &w, &mut y),
        200,
        7,
    );
    (t, 2.0 * (m * k * n) as f64 / t.1 / 1e9)
}

fn main() {
    // `cargo bench -p farl-models -- mlp ppo infer ch wm` runs only the named sections.
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let run = |name: &str| args.is_empty() || args.iter().any(|a| a == name);
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
    println!("farl-models benchmark (RAYON_NUM_THREADS={threads}); each line: CPU time per op (wall time in brackets; they differ when the machine is shared)");
    let mut rng = farl_core::rng::rng_from_seed(0);
    // A discarded pass over the training shapes first: without it, whichever section was timed
    // first read 1.5× slower than the same section timed again (seen with one second of
    // warm-up steps too; allocator state of the large batches and the host's clock, presumably).
    for batch in [256, 4096] {
        mlp_step(Activation::Relu, batch, &mut rng);
    }

    if run("mlp") {
        println!("\n# fwd+bwd+Adam, 39-256-256-8 MLP, MSE loss (PyTorch CPU 2 threads @256: ReLU 1.4 ms, Tanh 1.7 ms, Mish 2.4 ms)");
        for act in [Activation::Relu, Activation::Tanh, Activation::Mish] {
            for batch in [256, 4096] {
                let t = mlp_step(act, batch, &mut rng);
                println!(
                    "mlp {act:?} batch {batch:5}: {:8.3} ms/step [{:8.3}]",
                    t.1 * 1e3,
                    t.0 * 1e3
                );
            }
        }
    }
    if run("ppo") {
        println!("\n# PPO-clip step of the Gaussian policy 39-256-256 (tanh mean, log-prob + entropy) — goal ≤ 1.4–2.4 ms @256");
        for mode in [StdMode::StateDependent, StdMode::Parameter] {
            let mut pi = GaussianPolicy::new(
                GaussianPolicyConfig::new(OBS, ACT)
                    .hidden(&[256, 256])
                    .std_mode(mode),
                1,
            );
            for batch in [256, 4096] {
                let t = ppo_step(&mut pi, batch, &mut rng);
                println!(
                    "policy {mode:?} batch {batch:5}: {:8.3} ms/step [{:8.3}]",
                    t.1 * 1e3,
                    t.0 * 1e3
                );
            }
        }
    }
    let pi = GaussianPolicy::new(GaussianPolicyConfig::new(OBS, ACT).hidden(&[256, 256]), 1);
    if run("infer") {
        println!("\n# batched policy inference (act_batch, Mean), per row");
        for batch in [1usize, 8, 64] {
            let obs =
                Array2::from_shape_vec((batch, OBS), rand_vec(&mut rng, batch * OBS)).unwrap();
            let mut out = Array2::zeros((batch, ACT));
            let mut r = farl_core::rng::rng_from_seed(1);
            let t = time(
                || {
                    pi.act_batch(obs.view(), ActMode::Mean, &mut r, out.view_mut())
                        .unwrap()
                },
                200,
                7,
            );
            println!(
                "policy act batch {batch:3}: {:8.2} µs/row, {:8.2} µs/call [{:8.2}]",
                t.1 * 1e6 / batch as f64,
                t.1 * 1e6,
                t.0 * 1e6
            );
        }
    }
    if run("ch") {
        for layers in [2usize, 1] {
            let mut cfg = WorldModelConfig::new(OBS, ACT);
            cfg.mlp_layers = layers;
            let wm = WorldModel::new(cfg, 2).unwrap();
            println!("\n# C_H rollout, H = 5, latent 128, {layers} hidden layer(s) of 256 per component, task policy 39-256-256 (goal ≤ 50 µs/row @64)");
            for batch in [1usize, 8, 64] {
                let obs =
                    Array2::from_shape_vec((batch, OBS), rand_vec(&mut rng, batch * OBS)).unwrap();
                let acts =
                    Array2::from_shape_vec((batch, ACT), rand_vec(&mut rng, batch * ACT)).unwrap();
                let mut out = vec![0.0; batch];
                let t = time(
                    || {
                        wm.constraint_rollout_into(obs.view(), acts.view(), &pi, 5, 0.9, &mut out)
                            .unwrap()
                    },
                    20,
                    7,
                );
                println!(
                    "C_H batch {batch:3}: {:8.2} µs/row, {:8.2} µs/call [{:8.2}]",
                    t.1 * 1e6 / batch as f64,
                    t.1 * 1e6,
                    t.0 * 1e6
                );
            }
        }
    }
    if run("ch-ensemble") {
        // What the shield runs: `farl pretrain`'s world models (latent 64, hidden 128), H = 10,
        // one row per env of a 16-env VecEnv, 1–3 ensemble members.
        let members: Vec<WorldModel> = (0..3)
            .map(|k| WorldModel::new(WorldModelConfig::new(OBS, ACT).latent(64).hidden(128), k))
            .collect::<Result<_, _>>()
            .unwrap();
        println!(
            "\n# C_H ensemble, H = 10, latent 64, hidden 128, task policy 39-256-256, 16 rows"
        );
        let batch = 16;
        let obs = Array2::from_shape_vec((batch, OBS), rand_vec(&mut rng, batch * OBS)).unwrap();
        let acts = Array2::from_shape_vec((batch, ACT), rand_vec(&mut rng, batch * ACT)).unwrap();
        let mut out = vec![0.0; batch];
        for k in 1..=3 {
            let t = time(
                || {
                    farl_models::ensemble_constraint_rollout_into(
                        &members[..k],
                        obs.view(),
                        acts.view(),
                        &pi,
                        10,
                        0.9,
                        &mut out,
                    )
                    .unwrap()
                },
                20,
                7,
            );
            println!(
                "C_H {k} member(s): {:8.2} µs/call [{:8.2}]",
                t.1 * 1e6,
                t.0 * 1e6
            );
        }
    }
    if run("gemm") {
        println!("\n# inference GEMM alone (64 x 256 x 256)");
        let (t, gflops) = gemm_rate(&mut rng, 64, 256, 256);
        println!(
            "gemm 64x256x256: {:8.2} µs/call = {gflops:6.1} GFLOP/s (CPU time) [{:8.2} µs wall]",
            t.1 * 1e6,
            t.0 * 1e6
        );
    }
    if run("wm") {
        // The GEMM's rate at a training product's shape, measured here: the bound below.
        let (_, gflops) = gemm_rate(&mut rng, 256, 256, 256);
        println!("\n# world-model train step (full loss + Adam + Polyak; the batch's halves on two threads): wall time per step [CPU time], against the time its weight products need on one core at the GEMM's {gflops:.1} GFLOP/s (256x256x256)");
        // `farl pretrain`'s default shape, then the larger one of the C_H benchmarks above.
        for (latent, hidden, batch, h) in [
            (64usize, 128usize, 128usize, 10usize),
            (128, 256, 64, 5),
            (128, 256, 256, 5),
        ] {
            let cfg = WorldModelConfig::new(OBS, ACT)
                .latent(latent)
                .hidden(hidden)
                .horizon(h);
            let mut wm = WorldModel::new(cfg, 3).unwrap();
            let b = SequenceBatch {
                batch,
                horizon: h,
                obs_dim: OBS,
                act_dim: ACT,
                obs: rand_vec(&mut rng, (h + 1) * batch * OBS),
                actions: rand_vec(&mut rng, h * batch * ACT),
                rewards: rand_vec(&mut rng, h * batch),
                costs: (0..h * batch).map(|i| (i % 7 == 0) as u8 as f32).collect(),
                terminated: vec![false; h * batch],
                mask: vec![1.0; h * batch],
            };
            let t = time(
                || {
                    wm.train_step(&b).unwrap();
                },
                3,
                5,
            );
            let bound = wm.train_step_flops(batch) / (gflops * 1e9);
            println!(
                "world model latent {latent} hidden {hidden} H {h:2} batch {batch:3}: {:7.2} ms/step [{:7.2}], FLOP bound {:6.2} ms: {:.2}x wall, {:.2}x CPU",
                t.0 * 1e3,
                t.1 * 1e3,
                bound * 1e3,
                t.0 / bound,
                t.1 / bound
            );
        }
    }
}
