//! `cargo bench -p farl-algos --bench mppi`: one plan of the `mppi` recovery at its default
//! budget (512 sequences × H 10 × 6 refits) in a world model of `farl pretrain`'s default shape
//! (latent 64, hidden 128; obs 39, act 4), for 1, 4 and 16 flagged observations at once. Prints
//! the wall time per plan, the GFLOP/s its weight products achieve, and the GEMM's own rate at
//! a product of the plan's shape times the threads the plan's two halves run on: the limit this
//! code can reach on this machine.

use std::time::Instant;

use farl_algos::mppi::{Mppi, MppiConfig, WorldModelPlanner};
use farl_models::nn::gemm::{matmul_packed, PackedMatrix};
use farl_models::{WorldModel, WorldModelConfig};
use ndarray::Array2;
use rand::Rng;

const OBS: usize = 39;
const ACT: usize = 4;

/// Mean wall seconds per call of `f` over at least 1 s, after two warm-up calls.
fn seconds_per_call(mut f: impl FnMut()) -> f64 {
    f();
    f();
    let (t0, mut n) = (Instant::now(), 0);
    while n < 3 || t0.elapsed().as_secs_f64() < 1.0 {
        f();
        n += 1;
    }
    t0.elapsed().as_secs_f64() / n as f64
}

fn main() {
    let mut rng = farl_core::rng::rng_from_seed(1);
    let cfg = MppiConfig::default();
    let (samples, iterations) = (cfg.samples, cfg.iterations);
    let horizon = cfg
        .horizon
        .unwrap_or(farl_algos::world_model_critic::DEFAULT_HORIZON);
    let wm = WorldModel::new(WorldModelConfig::new(OBS, ACT).latent(64).hidden(128), 2).unwrap();
    let (step_flops, value_flops) = (wm.latent_step_flops(1), wm.latent_value_flops(1));
    let mut mppi = Mppi::new(cfg, WorldModelPlanner(wm), 3).unwrap();

    // The limit: the GEMM alone on a product of the plan's shape (512 rows, hidden 128).
    let (m, k, n) = (samples, 128, 128);
    let x: Vec<f32> = (0..m * k).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let w: Vec<f32> = (0..k * n).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let w = PackedMatrix::pack(&w, k, n);
    let mut y = vec![0.0; m * n];
    let t = seconds_per_call(|| matmul_packed(&x, m, &w, &mut y));
    let per_core = 2.0 * (m * k * n) as f64 / t / 1e9;
    let threads = rayon::current_num_threads().min(2);
    let peak = per_core * threads as f64;
    println!("# MPPI plan: {samples} sequences x H {horizon} x {iterations} refits, world model latent 64 hidden 128, halves on {threads} thread(s)");
    println!("gemm {m}x{k}x{n} alone: {per_core:6.1} GFLOP/s on one core; limit {peak:6.1} GFLOP/s on {threads}");
    for rows in [1usize, 4, 16] {
        let obs = Array2::from_shape_fn((rows, OBS), |_| rng.gen_range(-1.0f32..1.0));
        let mean = Array2::<f32>::zeros((rows, ACT));
        let t = seconds_per_call(|| {
            mppi.plan(obs.view(), mean.view()).unwrap();
        });
        let sequences = (rows * samples) as f64;
        let flops = iterations as f64 * sequences * (horizon as f64 * step_flops + value_flops);
        let rate = flops / t / 1e9;
        println!(
            "plan for {rows:2} observation(s): {:8.2} ms = {rate:6.1} GFLOP/s ({:.2}x below the limit)",
            t * 1e3,
            peak / rate
        );
    }
}
