//! Development aid: which behaviour-cloning head and loss clone fragile-push-wall's noisy expert
//! best, measured by the clone's action error against the demos' expected label and by real
//! episodes (README, "fragile-push-wall's clones hover"). Nothing here is used by `farl`.
//!
//! `cargo run --release -p farl-algos --example mixture_bc_probe -- DEMOS_DIR TASK SEED [K] [STEPS] [INITS]`
//! trains INITS (3) clones for STEPS (4000) BC steps and evaluates them for real (`EPISODES`,
//! 100). The default head is a mixture of K (3) Gaussians acting with the mean of its most
//! probable component; K = 1 is the plain Gaussian clone. Env: `LOSS=mse` (K = 1) fits the mean by
//! squared error instead of the likelihood; `HEAD=cat` (`BINS`, 21) a per-dimension categorical
//! acting with its most probable bin; `FEAT=rel` adds the hand→object and object→goal offsets as
//! inputs, `FEAT=fourier` sin/cos of the hand and object positions at 2–20 cm periods; `SMOOTH=W` replaces each label by the mean of the next W actions; `CHUNK=k` (K = 1) predicts the next k actions and executes them
//! with ACT's temporal ensembling (`CHUNK_M`, 0.1); `TEMP=τ` acts with τ·σ of noise around
//! the mean; `KEYFRAME=w` samples the `KF_FRAC` (0.18) of rows where the demos' action
//! switches most (`farl_algos::uni_o4::switch_scores` over `KF_W`, 8, steps) w times as often;
//! `WIDTH` (256), `LR` (1e-3).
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
    /// Extra inputs: none, the hand→object and object→goal offsets (FEAT=rel), or Fourier
    /// features of the hand and object positions (FEAT=fourier).
    feat: Feat,
    /// Acting noise as a fraction of the most probable component's σ (TEMP; 0 = its mean).
    temp: f32,
}

/// Extra policy inputs of the probe.
#[derive(Clone, Copy, PartialEq)]
enum Feat {
    None,
    Rel,
    Fourier,
}

/// Normalised observation rows, each followed by its `feat` inputs.
fn network_input(norm: &ObsNormalizer, feat: Feat, dev: &Dev, rows: &[&[f32]]) -> Mat {
    let width = norm.mean.len() + feat.extra();
    let mut v = Vec::with_capacity(rows.len() * width);
    for r in rows {
        for (d, &x) in r.iter().enumerate() {
            v.push(norm.normalize(d, x));
        }
        feat.push(r, &mut v);
    }
    dev.tensor_from_vec(v, (rows.len(), width))
}

/// Extra inputs of FEAT=rel.
const REL_FEATURES: usize = 6;
/// Spatial periods (m) of FEAT=fourier's sin/cos pairs, per hand and object coordinate.
const FOURIER_PERIODS: [f32; 4] = [0.2, 0.08, 0.04, 0.02];

impl Feat {
    fn extra(self) -> usize {
        match self {
            Feat::None => 0,
            Feat::Rel => REL_FEATURES,
            Feat::Fourier => 6 * 2 * FOURIER_PERIODS.len(),
        }
    }

    fn push(self, r: &[f32], v: &mut Vec<f32>) {
        match self {
            Feat::None => {}
            Feat::Rel => {
                for d in 0..3 {
                    v.push((r[4 + d] - r[d]) / 0.02);
                }
                for d in 0..3 {
                    v.push((r[36 + d] - r[4 + d]) / 0.02);
                }
            }
            Feat::Fourier => {
                for &i in &[0usize, 1, 2, 4, 5, 6] {
                    for p in FOURIER_PERIODS {
                        let w = std::f32::consts::TAU * r[i] / p;
                        v.push(w.sin());
                        v.push(w.cos());
                    }
                }
            }
        }
    }
}

impl MixturePolicy {
    fn new(
        obs_dim: usize,
        act_dim: usize,
        k: usize,
        width: usize,
        norm: ObsNormalizer,
        feat: Feat,
        seed: u64,
    ) -> Self {
        let mut rng = rng_from_seed(seed);
        let mut store = ParamStore::new();
        let trunk = Mlp::builder(obs_dim + feat.extra())
            .hidden(width, Activation::Relu)
            .hidden(width, Activation::Relu)
            .hidden(width, Activation::Relu)
            .build(&mut store, "trunk", &mut rng);
        let head = |store: &mut ParamStore, name: &str, out, act, rng: &mut _| {
            Mlp::builder(width)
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
            feat,
            temp: 0.0,
        }
    }

    fn input(&self, dev: &Dev, rows: &[&[f32]]) -> Mat {
        network_input(&self.norm, self.feat, dev, rows)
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

    /// Mean squared error of the first component's mean (the other heads get no gradient): the
    /// mean fitted without a learned σ weighting the rows.
    fn mse(&self, x: Mat, actions: &Mat) -> Tensor<(), f32, Dev, OwnedTape<f32, Dev>> {
        let h = self.trunk.forward(&self.store, trace(x));
        let mean = self.means[0].forward(&self.store, h);
        (mean - actions.clone()).square().mean()
    }

    /// Mean action of the most probable component; with `log_std`, also that component's
    /// clamped log σ (one trunk pass for both).
    fn mode(&self, obs: &[f32], out: &mut [f32], log_std: Option<&mut [f32]>) {
        let dev = self.store.dev();
        let x = self.input(dev, &[obs]);
        let h = self.trunk.forward(&self.store, x);
        let l = self.logits.forward(&self.store, h.clone()).as_vec();
        let best = (0..l.len())
            .max_by(|&a, &b| l[a].total_cmp(&l[b]))
            .expect("components");
        if let Some(ls) = log_std {
            let v = self.log_stds[best].forward(&self.store, h.clone()).as_vec();
            for (o, x) in ls.iter_mut().zip(v) {
                *o = x.clamp(-5.0, 0.0);
            }
        }
        let m = self.means[best].forward(&self.store, h).as_vec();
        out.copy_from_slice(&m);
    }
}

/// Per action dimension, a categorical over `bins` equal bins of [−1, 1] (HEAD=cat): trained by
/// cross-entropy, it acts with each dimension's most probable bin, refined by the probability-
/// weighted centre of that bin and its two neighbours, so it picks one of two modes at a
/// switch instead of averaging them.
struct CategoricalPolicy {
    store: ParamStore,
    norm: ObsNormalizer,
    trunk: Mlp,
    head: Mlp,
    obs_dim: usize,
    act_dim: usize,
    bins: usize,
}

impl CategoricalPolicy {
    fn new(
        obs_dim: usize,
        act_dim: usize,
        bins: usize,
        width: usize,
        norm: ObsNormalizer,
        seed: u64,
    ) -> Self {
        let mut rng = rng_from_seed(seed);
        let mut store = ParamStore::new();
        let trunk = Mlp::builder(obs_dim)
            .hidden(width, Activation::Relu)
            .hidden(width, Activation::Relu)
            .hidden(width, Activation::Relu)
            .build(&mut store, "trunk", &mut rng);
        let head = Mlp::builder(width)
            .out(act_dim * bins, Activation::Identity)
            .init(Init::Orthogonal { gain: 0.01 })
            .build(&mut store, "logits", &mut rng);
        Self {
            store,
            norm,
            trunk,
            head,
            obs_dim,
            act_dim,
            bins,
        }
    }

    fn input(&self, dev: &Dev, rows: &[&[f32]]) -> Mat {
        network_input(&self.norm, Feat::None, dev, rows)
    }

    fn bin_of(&self, a: f32) -> usize {
        let b = ((a.clamp(-1.0, 1.0) + 1.0) / 2.0 * self.bins as f32) as usize;
        b.min(self.bins - 1)
    }

    fn centre(&self, b: usize) -> f32 {
        -1.0 + (b as f32 + 0.5) * 2.0 / self.bins as f32
    }

    /// Mean cross-entropy over rows and action dims, differentiable.
    fn loss(&self, x: Mat, actions: &[f32]) -> Tensor<(), f32, Dev, OwnedTape<f32, Dev>> {
        let rows = x.shape().0;
        let (ad, nb) = (self.act_dim, self.bins);
        let dev = self.store.dev().clone();
        let h = self.trunk.forward(&self.store, trace(x));
        let logits = self.head.forward(&self.store, h);
        let mut slices: Vec<Mat<OwnedTape<f32, Dev>>> = (0..ad - 1)
            .map(|d| slice_cols(logits.with_empty_tape(), d * nb, (d + 1) * nb))
            .collect();
        slices.push(slice_cols(logits, (ad - 1) * nb, ad * nb));
        let mut total: Option<Tensor<(), f32, Dev, OwnedTape<f32, Dev>>> = None;
        for (d, l) in slices.into_iter().enumerate() {
            let mut onehot = vec![0.0f32; rows * nb];
            for r in 0..rows {
                onehot[r * nb + self.bin_of(actions[r * ad + d])] = 1.0;
            }
            let t = dev.tensor_from_vec(onehot, (rows, nb));
            let ce =
                (l.log_softmax::<Axis<1>>() * t).sum::<Rank0, _>() * (-1.0 / (rows * ad) as f32);
            total = Some(match total {
                None => ce,
                Some(acc) => acc + ce,
            });
        }
        total.expect("one action dim")
    }
}

impl Policy for CategoricalPolicy {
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
        let dev = self.store.dev();
        let x = self.input(dev, &[obs]);
        let h = self.trunk.forward(&self.store, x);
        let l = self.head.forward(&self.store, h).as_vec();
        let nb = self.bins;
        for (d, out) in act_out.iter_mut().enumerate() {
            let z = &l[d * nb..(d + 1) * nb];
            let best = (0..nb)
                .max_by(|&a, &b| z[a].total_cmp(&z[b]))
                .expect("bins");
            let lo = best.saturating_sub(1);
            let hi = (best + 1).min(nb - 1);
            let (mut w, mut acc) = (0.0f32, 0.0f32);
            for b in lo..=hi {
                let p = (z[b] - z[best]).exp();
                w += p;
                acc += p * self.centre(b);
            }
            *out = acc / w;
        }
        Ok(())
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
        rng: &mut dyn rand::RngCore,
        act_out: &mut [f32],
    ) -> farl_core::Result<()> {
        if self.temp <= 0.0 {
            self.mode(obs, act_out, None);
            return Ok(());
        }
        let mut ls = vec![0.0f32; act_out.len()];
        self.mode(obs, act_out, Some(&mut ls));
        for (a, ls) in act_out.iter_mut().zip(ls) {
            let z: f32 = rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng);
            *a = (*a + self.temp * ls.exp() * z).clamp(-1.0, 1.0);
        }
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
    let episodes: usize = env_or("EPISODES", 100);
    let mse = std::env::var("LOSS").is_ok_and(|l| l == "mse");
    anyhow::ensure!(!mse || k == 1, "LOSS=mse needs K = 1");
    let width: usize = env_or("WIDTH", 256);
    let lr: f32 = env_or("LR", 1e-3);
    let smooth: usize = env_or("SMOOTH", 1);
    let temp: f32 = env_or("TEMP", 0.0);
    let feat = match std::env::var("FEAT").as_deref() {
        Ok("rel") => Feat::Rel,
        Ok("fourier") => Feat::Fourier,
        Ok(other) => anyhow::bail!("FEAT={other}: expected rel or fourier"),
        Err(_) => Feat::None,
    };
    let all = load_data_dir(&dir)?;
    let data = all.filter_kind(DemoKind::Task);
    let labels = forward_mean_actions(&data, smooth);
    // KEYFRAME=w: the library's switch weighting (`UniO4Config::bc_switch_weight`) on this clone.
    let cumulative = match std::env::var("KEYFRAME")
        .ok()
        .and_then(|s| s.parse::<f32>().ok())
    {
        None => None,
        Some(boost) => {
            let window: usize = env_or("KF_W", 8);
            let fraction: f32 = env_or("KF_FRAC", 0.18);
            let w = farl_algos::uni_o4::switch_weights(&data, boost, window, fraction);
            println!(
                "keyframes: {} of {} rows (window {window}) weighted {boost}x",
                w.iter().filter(|&&x| x != 1.0).count(),
                w.len()
            );
            let mut acc = 0.0;
            Some(
                w.iter()
                    .map(|&x| {
                        acc += x as f64;
                        acc
                    })
                    .collect::<Vec<f64>>(),
            )
        }
    };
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
    if std::env::var("HEAD").is_ok_and(|h| h == "cat") {
        let bins: usize = env_or("BINS", 21);
        for init in 0..inits {
            let mut pi = CategoricalPolicy::new(
                od,
                ad,
                bins,
                width,
                norm.clone(),
                derive_seed(seed, 100 + init as u64),
            );
            let t = std::time::Instant::now();
            let fit = Fit {
                data: &data,
                labels: &labels,
                steps,
                lr,
                seed: derive_seed(seed, 200 + init as u64),
                cumulative: cumulative.as_deref(),
            };
            let last = fit.run(
                &mut pi,
                |p| &mut p.store,
                |p, obs, acts| p.loss(p.input(p.store.dev(), obs), acts),
            );
            let what = format!("{bins} bins, cross-entropy {last:.3}");
            report(&mut env, &pi, &data, task, episodes, seed, init, &what, t)?;
        }
        return Ok(());
    }
    if let Some(chunk) = std::env::var("CHUNK")
        .ok()
        .and_then(|c| c.parse::<usize>().ok())
    {
        anyhow::ensure!(k == 1, "CHUNK needs K = 1");
        let m: f32 = env_or("CHUNK_M", 0.1);
        let chunks = chunk_labels(&data, chunk);
        for init in 0..inits {
            let mut pi = MixturePolicy::new(
                od,
                ad * chunk,
                1,
                width,
                norm.clone(),
                feat,
                derive_seed(seed, 100 + init as u64),
            );
            let t = std::time::Instant::now();
            let fit = Fit {
                data: &data,
                labels: &chunks,
                steps,
                lr,
                seed: derive_seed(seed, 200 + init as u64),
                cumulative: cumulative.as_deref(),
            };
            let last = fit.run(
                &mut pi,
                |p| &mut p.store,
                |p, obs, acts| {
                    let dev = p.store.dev();
                    let a = dev.tensor_from_vec(acts.to_vec(), (obs.len(), ad * chunk));
                    p.mse(p.input(dev, obs), &a)
                },
            );
            let exec = ChunkExecutor {
                pi,
                chunk,
                act_dim: ad,
                m,
                recent: std::cell::RefCell::new(std::collections::VecDeque::new()),
            };
            let (mut ret, mut successes, mut failures) = (0.0f64, 0usize, 0usize);
            let mut bufs = farl_envs::rollout::EpisodeBuffers::new(&env);
            for i in 0..episodes {
                exec.recent.borrow_mut().clear();
                let o = farl_envs::rollout::run_episode(
                    &mut env,
                    &exec,
                    0.0,
                    farl_envs::rollout::episode_seed(derive_seed(seed, 7), i),
                    &mut bufs,
                    |_| {},
                )?;
                ret += o.ret as f64 / episodes as f64;
                successes += o.success as usize;
                failures += o.failure as usize;
            }
            println!(
                "init {init}: chunk {chunk}, m {m}, chunk MSE {last:.3} ({:.0}s)  real {:.1}  success {:.2}  failures {failures}",
                t.elapsed().as_secs_f32(),
                100.0 * ret / expert,
                successes as f64 / episodes as f64,
            );
        }
        return Ok(());
    }
    for init in 0..inits {
        let mut pi = MixturePolicy::new(
            od,
            ad,
            k,
            width,
            norm.clone(),
            feat,
            derive_seed(seed, 100 + init as u64),
        );
        pi.temp = temp;
        let t = std::time::Instant::now();
        let fit = Fit {
            data: &data,
            labels: &labels,
            steps,
            lr,
            seed: derive_seed(seed, 200 + init as u64),
            cumulative: cumulative.as_deref(),
        };
        let last = fit.run(
            &mut pi,
            |p| &mut p.store,
            |p, obs, acts| {
                let dev = p.store.dev();
                let a = dev.tensor_from_vec(acts.to_vec(), (obs.len(), ad));
                let x = p.input(dev, obs);
                if mse {
                    p.mse(x, &a)
                } else {
                    p.nll(x, &a)
                }
            },
        );
        report(
            &mut env,
            &pi,
            &data,
            task,
            episodes,
            seed,
            init,
            &format!("loss {last:.3}"),
            t,
        )?;
    }
    Ok(())
}

/// The environment variable `name` parsed, or `default` when it is unset or does not parse.
fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

/// A probe head's BC budget: `steps` Adam steps on minibatches of 256 random demo rows and their
/// `labels` rows, the minibatches drawn from `seed`.
struct Fit<'a> {
    data: &'a farl_core::Dataset,
    labels: &'a ndarray::Array2<f32>,
    steps: usize,
    lr: f32,
    seed: u64,
    /// Cumulative sampling weights of the rows (KEYFRAME); `None` samples them uniformly.
    cumulative: Option<&'a [f64]>,
}

/// A differentiable scalar loss.
type Loss = Tensor<(), f32, Dev, OwnedTape<f32, Dev>>;

impl Fit<'_> {
    /// Trains `pi` (whose parameters `store` reaches) on `loss(pi, observation rows, flat label
    /// rows)`; returns the last minibatch's loss.
    fn run<P>(
        &self,
        pi: &mut P,
        store: impl Fn(&mut P) -> &mut ParamStore,
        loss: impl Fn(&P, &[&[f32]], &[f32]) -> Loss,
    ) -> f32 {
        let mut adam = Adam::new(AdamConfig::default().lr(self.lr));
        let mut rng = rng_from_seed(self.seed);
        let mut last = 0.0;
        for _ in 0..self.steps {
            let idx: Vec<usize> = (0..256)
                .map(|_| match self.cumulative {
                    None => rng.gen_range(0..self.data.len()),
                    Some(c) => {
                        let u = rng.gen::<f64>() * c[c.len() - 1];
                        c.partition_point(|&x| x <= u).min(c.len() - 1)
                    }
                })
                .collect();
            let obs: Vec<&[f32]> = idx.iter().map(|&i| self.data.get(i).obs).collect();
            let acts: Vec<f32> = idx
                .iter()
                .flat_map(|&i| self.labels.row(i).to_vec())
                .collect();
            let l = loss(pi, &obs, &acts);
            last = l.array();
            let mut g = l.backward();
            adam.step(store(pi), &mut g);
        }
        last
    }
}

/// Prints one trained clone's action error and real return (`what`: its head and final loss).
#[allow(clippy::too_many_arguments)]
fn report(
    env: &mut FailureBench,
    pi: &dyn Policy,
    data: &farl_core::Dataset,
    task: Task,
    episodes: usize,
    seed: u64,
    init: usize,
    what: &str,
    started: std::time::Instant,
) -> anyhow::Result<()> {
    let (e_mean, e_med, e_p90) = action_error(pi, data, task)?;
    let s = evaluate(env, pi, 0.0, episodes, derive_seed(seed, 7))?;
    println!(
        "init {init}: {what} ({:.0}s)  |clone - E[clip(expert + noise)]| xyz mean {e_mean:.3} median {e_med:.3} p90 {e_p90:.3}  real {:.1}  success {:.2}  failures {}",
        started.elapsed().as_secs_f32(),
        100.0 * s.mean_return / expert_reference_return(task),
        s.success_rate,
        s.failure_episodes
    );
    Ok(())
}

/// Mean, median and 90th percentile over the demo states of the clone's mean |error| in the hand's
/// three action dims, against the demos' expected label E[clip(expert + N(0, σ²))].
fn action_error(
    pi: &dyn Policy,
    data: &farl_core::Dataset,
    task: Task,
) -> anyhow::Result<(f64, f64, f64)> {
    let scripted = farl_envs::scripted::expert(task);
    let sigma = farl_envs::demos::medium_expert_noise(task) as f64;
    let mut rng = rng_from_seed(0);
    let (mut a, mut b) = (vec![0.0f32; data.act_dim()], vec![0.0f32; data.act_dim()]);
    let mut errs = Vec::with_capacity(data.len());
    for row in data.obs().rows() {
        let o = row.as_slice().expect("dataset rows are contiguous");
        pi.act(o, ActMode::Mean, &mut rng, &mut a)?;
        scripted.act(o, ActMode::Mean, &mut rng, &mut b)?;
        let e: f64 = (0..3)
            .map(|d| {
                (a[d] as f64 - farl_envs::scripted::expected_noisy_action(b[d] as f64, sigma)).abs()
            })
            .sum::<f64>()
            / 3.0;
        errs.push(e);
    }
    errs.sort_by(f64::total_cmp);
    let n = errs.len();
    Ok((
        errs.iter().sum::<f64>() / n as f64,
        errs[n / 2],
        errs[n * 9 / 10],
    ))
}

/// Each action replaced by the mean of the next `window` actions of its episode (fewer at its
/// end). A feedback expert corrects its own action noise on the next step, so over a window the
/// noise largely cancels while the intended motion adds up.
fn forward_mean_actions(data: &farl_core::Dataset, window: usize) -> ndarray::Array2<f32> {
    let acts = data.actions();
    let mut out = acts.to_owned();
    for ep in data.episodes() {
        for t in ep.range.clone() {
            let end = (t + window.max(1)).min(ep.range.end);
            let mut row = out.row_mut(t);
            row.fill(0.0);
            for u in t..end {
                row += &acts.row(u);
            }
            row /= (end - t) as f32;
        }
    }
    out
}

/// Each row: the next `chunk` actions of its episode, concatenated, the episode's last action
/// repeated past its end (CHUNK=k).
fn chunk_labels(data: &farl_core::Dataset, chunk: usize) -> ndarray::Array2<f32> {
    let acts = data.actions();
    let ad = data.act_dim();
    let mut out = ndarray::Array2::zeros((data.len(), ad * chunk));
    for ep in data.episodes() {
        for t in ep.range.clone() {
            for j in 0..chunk {
                let u = (t + j).min(ep.range.end - 1);
                out.row_mut(t)
                    .slice_mut(ndarray::s![j * ad..(j + 1) * ad])
                    .assign(&acts.row(u));
            }
        }
    }
    out
}

/// ACT-style temporal ensembling: every step predicts a chunk of the next `chunk` actions, and
/// the action executed is the average of every live chunk's prediction for this step, the older
/// chunks weighted exp(−m·i) higher (i = 0 the oldest). Clear `recent` at each episode start.
struct ChunkExecutor {
    pi: MixturePolicy,
    chunk: usize,
    act_dim: usize,
    m: f32,
    /// The live chunks, newest first.
    recent: std::cell::RefCell<std::collections::VecDeque<Vec<f32>>>,
}

impl Policy for ChunkExecutor {
    fn obs_dim(&self) -> usize {
        self.pi.obs_dim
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
        let mut c = vec![0.0f32; self.act_dim * self.chunk];
        self.pi.mode(obs, &mut c, None);
        let mut recent = self.recent.borrow_mut();
        recent.push_front(c);
        recent.truncate(self.chunk);
        let n = recent.len();
        act_out.fill(0.0);
        let mut total = 0.0;
        // recent[age] was predicted `age` steps ago: its entry `age` is for this step.
        for (age, c) in recent.iter().enumerate() {
            let w = (-self.m * (n - 1 - age) as f32).exp();
            total += w;
            for d in 0..self.act_dim {
                act_out[d] += w * c[age * self.act_dim + d];
            }
        }
        for a in act_out.iter_mut() {
            *a /= total;
        }
        Ok(())
    }
}
