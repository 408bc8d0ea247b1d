//! Development aid: does a mixture-of-Gaussians clone of the task demos avoid the unimodal clone's
//! hover at the scripted expert's switches (README, "fragile-push-wall's clones hover")?
//!
//! `cargo run --release -p farl-algos --example mixture_bc_probe -- DEMOS_DIR TASK SEED [K] [STEPS] [INITS]`
//! trains INITS (3) clones with K (3) components for STEPS (4000) BC steps, each acting with the
//! mean of its most probable component, and evaluates them for real (`EPISODES`, 100). K = 1 is
//! the plain Gaussian clone, for comparison. Nothing here is used by `farl`; it is a measurement.
use farl_algos::pretrain::load_data_dir;
use farl_core::rng::{derive_seed, rng_from_seed};
use farl_core::{ActMode, DemoKind, ObsNormalizer, Policy};
use farl_envs::reference::{expert_reference_return, mean_normalized_return};
use farl_envs::rollout::evaluate;
use farl_envs::{FailureBench, Task, TaskConfig};
use farl_models::dist::DiagGaussian;
use farl_models::nn::ops::slice_cols;
use farl_models::nn::{trace, Activation, Adam, AdamConfig, Dev, Init, Mat, Mlp, ParamStore};
use rand::Rng;

use dfdx::prelude::*;

/// K Gaussian components (tanh means, state-dependent log σ) and their logits on one trunk.
struct MixturePolicy {
    store: ParamStore,
    norm: ObsNormalizer,
    trunk: Mlp,
    means: Vec<Mlp>,
    log_stds: Vec<Mlp>,
    logits: Mlp,
    obs_dim: usize,
    act_dim: usize,
}

impl MixturePolicy {
    fn new(obs_dim: usize, act_dim: usize, k: usize, norm: ObsNormalizer, seed: u64) -> Self {
        let mut rng = rng_from_seed(seed);
        let mut store = ParamStore::new();
        let trunk = Mlp::builder(obs_dim)
            .hidden(256, Activation::Relu)
            .hidden(256, Activation::Relu)
            .hidden(256, Activation::Relu)
            .build(&mut store, "trunk", &mut rng);
        let head = |store: &mut ParamStore, name: &str, out, act, rng: &mut _| {
            Mlp::builder(256)
                .out(out, act)
                .init(Init::Orthogonal { gain: 0.01 })
                .build(store, name, rng)
        };
        let means: Vec<Mlp> = (0..k)
            .map(|i| {
                head(
                    &mut store,
                    &format!("mean{i}"),
                    act_dim,
                    Activation::Tanh,
                    &mut rng,
                )
            })
            .collect();
        // Spread the components' initial means so they do not start as one.
        for m in &means {
            let b = m.layers[0].b;
            let v: Vec<f32> = (0..act_dim).map(|_| rng.gen_range(-0.5..0.5)).collect();
            store.set_values(b, &v).expect("bias length");
        }
        let log_stds: Vec<Mlp> = (0..k)
            .map(|i| {
                let h = head(
                    &mut store,
                    &format!("ls{i}"),
                    act_dim,
                    Activation::Identity,
                    &mut rng,
                );
                store
                    .set_values(h.layers[0].b, &vec![-0.5; act_dim])
                    .expect("bias length");
                h
            })
            .collect();
        let logits = head(&mut store, "logits", k, Activation::Identity, &mut rng);
        Self {
            store,
            norm,
            trunk,
            means,
            log_stds,
            logits,
            obs_dim,
            act_dim,
        }
    }

    fn input(&self, dev: &Dev, rows: &[&[f32]]) -> Mat {
        let mut v = Vec::with_capacity(rows.len() * self.obs_dim);
        for r in rows {
            for (d, &x) in r.iter().enumerate() {
                v.push((x - self.norm.mean[d]) / self.norm.std[d]);
            }
        }
        dev.tensor_from_vec(v, (rows.len(), self.obs_dim))
    }

    /// Mean log-likelihood of `actions` under the mixture, differentiable.
    fn nll(&self, x: Mat, actions: &Mat) -> Tensor<(), f32, Dev, OwnedTape<f32, Dev>> {
        let k = self.means.len();
        let rows = x.shape().0;
        let dev = self.store.dev().clone();
        let h = self.trunk.forward(&self.store, trace(x));
        let mut comps = Vec::with_capacity(k);
        for i in 0..k {
            let mean = self.means[i].forward(&self.store, h.with_empty_tape());
            let log_std = self.log_stds[i]
                .forward(&self.store, h.with_empty_tape())
                .clamp(-5.0, 0.0);
            comps.push(DiagGaussian { mean, log_std }.log_prob(actions));
        }
        // The logits head takes the trunk's tape, and the last slice takes the logits' tape, so
        // every branch ends up merged into the loss.
        let logits = self.logits.forward(&self.store, h);
        let lv = logits.as_vec();
        let mut slices: Vec<Mat<OwnedTape<f32, Dev>>> = (0..k - 1)
            .map(|i| slice_cols(logits.with_empty_tape(), i, i + 1))
            .collect();
        slices.push(slice_cols(logits, k - 1, k));
        let logit_cols: Vec<_> = slices.iter().map(|l| l.with_empty_tape()).collect();
        let comps: Vec<_> = comps.into_iter().zip(slices).map(|(c, l)| c + l).collect();
        // Stable log-sum-exp with a per-row constant shift (its gradient is exact).
        let lse = |cols: Vec<Mat<OwnedTape<f32, Dev>>>, shift: Vec<f32>| {
            let m = dev.tensor_from_vec(shift, (rows, 1));
            let mut it = cols.into_iter().map(|c| (c - m.clone()).exp());
            let first = it.next().expect("one component");
            it.fold(first, |acc, e| acc + e).ln() + m
        };
        let cv: Vec<Vec<f32>> = comps.iter().map(|c| c.as_vec()).collect();
        let shift_c: Vec<f32> = (0..rows)
            .map(|r| cv.iter().map(|c| c[r]).fold(f32::NEG_INFINITY, f32::max))
            .collect();
        let shift_l: Vec<f32> = (0..rows)
            .map(|r| {
                (0..k)
                    .map(|i| lv[r * k + i])
                    .fold(f32::NEG_INFINITY, f32::max)
            })
            .collect();
        let log_norm = lse(logit_cols, shift_l);
        (lse(comps, shift_c) - log_norm).mean().negate()
    }

    /// Mean action of the most probable component.
    fn mode(&self, obs: &[f32], out: &mut [f32]) {
        let dev = self.store.dev();
        let x = self.input(dev, &[obs]);
        let h = self.trunk.forward(&self.store, x);
        let l = self.logits.forward(&self.store, h.clone()).as_vec();
        let best = (0..l.len())
            .max_by(|&a, &b| l[a].total_cmp(&l[b]))
            .expect("components");
        let m = self.means[best].forward(&self.store, h).as_vec();
        out.copy_from_slice(&m);
    }
}

impl Policy for MixturePolicy {
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    fn act_dim(&self) -> usize {
        self.act_dim
    }
    fn act(
        &self,
        obs: &[f32],
        _mode: ActMode,
        _rng: &mut dyn rand::RngCore,
        act_out: &mut [f32],
    ) -> farl_core::Result<()> {
        self.mode(obs, act_out);
        Ok(())
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = std::path::PathBuf::from(&args[0]);
    let task = Task::from_name(&args[1])?;
    let seed: u64 = args[2].parse()?;
    let k: usize = args.get(3).map_or(Ok(3), |s| s.parse())?;
    let steps: usize = args.get(4).map_or(Ok(4000), |s| s.parse())?;
    let inits: usize = args.get(5).map_or(Ok(3), |s| s.parse())?;
    let episodes: usize = std::env::var("EPISODES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(100);
    let all = load_data_dir(&dir)?;
    let data = all.filter_kind(DemoKind::Task);
    let mut norm_data = data.clone();
    norm_data.extend_from(&all.filter_kind(DemoKind::Recovery))?;
    // As `farl pretrain`: the policy does not read the previous action's echo.
    let norm = norm_data
        .obs_normalizer()
        .ignoring(&farl_envs::action_echo_dims(task).collect::<Vec<_>>());
    println!(
        "demos: {} episodes, normalised {:.1}; {k} components, {steps} BC steps",
        data.episodes().len(),
        mean_normalized_return(task, &data)
    );
    let expert = expert_reference_return(task);
    let (od, ad) = (data.obs_dim(), data.act_dim());
    let mut env = FailureBench::new(task, TaskConfig::default());
    for init in 0..inits {
        let mut pi = MixturePolicy::new(
            od,
            ad,
            k,
            norm.clone(),
            derive_seed(seed, 100 + init as u64),
        );
        let mut adam = Adam::new(AdamConfig::default().lr(1e-3));
        let mut rng = rng_from_seed(derive_seed(seed, 200 + init as u64));
        let dev = pi.store.dev().clone();
        let t = std::time::Instant::now();
        let mut last = 0.0;
        for _ in 0..steps {
            let idx: Vec<usize> = (0..256).map(|_| rng.gen_range(0..data.len())).collect();
            let obs: Vec<&[f32]> = idx.iter().map(|&i| data.get(i).obs).collect();
            let acts: Vec<f32> = idx
                .iter()
                .flat_map(|&i| data.get(i).action.to_vec())
                .collect();
            let x = pi.input(&dev, &obs);
            let a = dev.tensor_from_vec(acts, (idx.len(), ad));
            let loss = pi.nll(x, &a);
            last = loss.array();
            let mut g = loss.backward();
            adam.step(&mut pi.store, &mut g);
        }
        let s = evaluate(&mut env, &pi, 0.0, episodes, derive_seed(seed, 7))?;
        println!(
            "init {init}: nll {last:.3} ({:.0}s)  real {:.1}  success {:.2}  failures {}",
            t.elapsed().as_secs_f32(),
            100.0 * s.mean_return / expert,
            s.success_rate,
            s.failure_episodes
        );
    }
    Ok(())
}
