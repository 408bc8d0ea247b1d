//! The Gaussian policy of Uni-O4 and online PPO: an MLP trunk, a tanh mean head
//! and a log-std (a learned vector or a state-dependent head), clamped to [log_std_min, log_std_max].

use dfdx::prelude::*;
use farl_core::{ActMode, ObsNormalizer, Policy};
use ndarray::{ArrayView2, ArrayViewMut2};
use rand::RngCore;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::{prepare_obs, FastCache};
use crate::dist::{gaussian_log_prob, DiagGaussian};
use crate::error::{check_dim, ModelError, Result};
use crate::nn::ops::repeat_rows;
use crate::nn::{Activation, Dev, FastMlp, FastScratch, Init, Mat, Mlp, ParamId, ParamStore};

/// Where the standard deviation comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StdMode {
    /// One learned log-std per action dimension (PPO's usual choice).
    Parameter,
    /// A linear head on the trunk (the Uni-O4 BC policy).
    StateDependent,
}

/// Sizes and options of a [`GaussianPolicy`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GaussianPolicyConfig {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Hidden widths of the trunk.
    pub hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: Activation,
    /// Where σ comes from.
    pub std_mode: StdMode,
    /// Lower clamp of log σ.
    pub log_std_min: f32,
    /// Upper clamp of log σ.
    pub log_std_max: f32,
    /// Initial log σ (parameter mode; the bias of the head in state-dependent mode).
    pub init_log_std: f32,
    /// Normalises raw observations before the trunk (the offline statistics).
    pub normalizer: Option<ObsNormalizer>,
}

impl GaussianPolicyConfig {
    /// Defaults: 3×256 ReLU, tanh mean, log σ ∈ [−5, 0].
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            hidden: vec![256, 256, 256],
            activation: Activation::Relu,
            std_mode: StdMode::StateDependent,
            log_std_min: -5.0,
            log_std_max: 0.0,
            init_log_std: -0.5,
            normalizer: None,
        }
    }

    /// Sets the hidden widths.
    pub fn hidden(mut self, hidden: &[usize]) -> Self {
        self.hidden = hidden.to_vec();
        self
    }

    /// Sets the σ mode.
    pub fn std_mode(mut self, mode: StdMode) -> Self {
        self.std_mode = mode;
        self
    }

    /// Sets the observation normaliser.
    pub fn normalizer(mut self, n: ObsNormalizer) -> Self {
        self.normalizer = Some(n);
        self
    }

    fn validate(&self) -> Result<()> {
        let max = crate::nn::params::MAX_LAYER_WIDTH;
        if !(1..=max).contains(&self.obs_dim) || !(1..=max).contains(&self.act_dim) {
            return Err(ModelError::Config(format!(
                "policy needs obs_dim and act_dim in 1..={max}"
            )));
        }
        if self.log_std_min >= self.log_std_max {
            return Err(ModelError::Config(
                "policy log_std_min must be < log_std_max".into(),
            ));
        }
        if let Some(n) = &self.normalizer {
            check_dim("policy normaliser mean", self.obs_dim, n.mean.len())?;
            check_dim("policy normaliser std", self.obs_dim, n.std.len())?;
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq)]
enum LogStd {
    Param(ParamId),
    Head(Mlp),
}

struct FastPolicy {
    trunk: FastMlp,
    mean: FastMlp,
    log_std: Result<FastMlp, Vec<f32>>,
    s1: FastScratch,
    s2: FastScratch,
    s3: FastScratch,
    x: Vec<f32>,
}

/// Gaussian policy with a tanh mean. Implements [`farl_core::Policy`] through an allocation-free
/// inference copy refreshed after each optimiser step.
pub struct GaussianPolicy {
    cfg: GaussianPolicyConfig,
    store: ParamStore,
    trunk: Mlp,
    mean: Mlp,
    log_std: LogStd,
    fast: FastCache<FastPolicy>,
}

impl Clone for GaussianPolicy {
    fn clone(&self) -> Self {
        Self {
            cfg: self.cfg.clone(),
            store: self.store.clone(),
            trunk: self.trunk.clone(),
            mean: self.mean.clone(),
            log_std: self.log_std.clone(),
            fast: FastCache::new(),
        }
    }
}

impl GaussianPolicy {
    /// Builds a policy with seeded initialisation. Panics on an invalid config; see
    /// [`GaussianPolicy::try_new`].
    pub fn new(cfg: GaussianPolicyConfig, seed: u64) -> Self {
        Self::try_new(cfg, seed).expect("valid policy config")
    }

    /// Builds a policy, refusing invalid configs.
    pub fn try_new(cfg: GaussianPolicyConfig, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let mut rng = farl_core::rng::rng_from_seed(seed);
        let mut store = ParamStore::new();
        let mut b = Mlp::builder(cfg.obs_dim);
        for &h in &cfg.hidden {
            b = b.hidden(h, cfg.activation);
        }
        // A trunk with no hidden layers would be empty; require one.
        if cfg.hidden.is_empty() {
            return Err(ModelError::Config(
                "policy needs at least one hidden layer".into(),
            ));
        }
        let trunk = b.build(&mut store, "pi.trunk", &mut rng)?;
        let width = trunk.out_dim();
        let mean = Mlp::builder(width)
            .out(cfg.act_dim, Activation::Tanh)
            .init(Init::Orthogonal { gain: 0.01 })
            .build(&mut store, "pi.mean", &mut rng)?;
        let log_std = match cfg.std_mode {
            StdMode::Parameter => LogStd::Param(store.add(
                "pi.log_std",
                1,
                cfg.act_dim,
                vec![cfg.init_log_std; cfg.act_dim],
            )),
            StdMode::StateDependent => {
                let head = Mlp::builder(width)
                    .out(cfg.act_dim, Activation::Identity)
                    .init(Init::Orthogonal { gain: 0.01 })
                    .build(&mut store, "pi.log_std", &mut rng)?;
                let b = head.layers[0].b;
                store
                    .set_values(b, &vec![cfg.init_log_std; cfg.act_dim])
                    .expect("bias length");
                LogStd::Head(head)
            }
        };
        Ok(Self {
            cfg,
            store,
            trunk,
            mean,
            log_std,
            fast: FastCache::new(),
        })
    }

    /// The config (saved in checkpoints).
    pub fn config(&self) -> &GaussianPolicyConfig {
        &self.cfg
    }

    /// The parameters.
    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    /// The parameters, mutably (for the optimiser).
    pub fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }

    /// The device.
    pub fn dev(&self) -> &Dev {
        self.store.dev()
    }

    /// Replaces the observation normaliser (e.g. with the offline statistics).
    pub fn set_normalizer(&mut self, n: Option<ObsNormalizer>) -> Result<()> {
        let mut cfg = self.cfg.clone();
        cfg.normalizer = n;
        cfg.validate()?;
        self.cfg = cfg;
        self.store.bump();
        Ok(())
    }

    /// Raw observations → the normalised input matrix of [`GaussianPolicy::dist`].
    pub fn obs_tensor(&self, obs: ArrayView2<'_, f32>) -> Result<Mat> {
        let mut v = Vec::new();
        prepare_obs(
            "policy",
            obs,
            self.cfg.obs_dim,
            self.cfg.normalizer.as_ref(),
            &mut v,
        )?;
        Ok(self
            .dev()
            .tensor_from_vec(v, (obs.nrows(), self.cfg.obs_dim)))
    }

    /// The action distribution for normalised observations `x` (put a tape on `x` with
    /// [`crate::nn::trace`] to differentiate).
    pub fn dist<T: Tape<f32, Dev> + Merge<T>>(&self, x: Mat<T>) -> DiagGaussian<T> {
        let h = self.trunk.forward(&self.store, x);
        let (lo, hi) = (self.cfg.log_std_min, self.cfg.log_std_max);
        match &self.log_std {
            LogStd::Head(head) => {
                let mean = self.mean.forward(&self.store, h.with_empty_tape());
                let log_std = head.forward(&self.store, h).clamp(lo, hi);
                DiagGaussian { mean, log_std }
            }
            LogStd::Param(id) => {
                let log_std = repeat_rows(h.with_empty_tape(), self.store.get(*id)).clamp(lo, hi);
                let mean = self.mean.forward(&self.store, h);
                DiagGaussian { mean, log_std }
            }
        }
    }

    /// log π(a|s) of every row for raw observations and actions, `dist(obs_tensor(obs))` without
    /// a tape (the behaviour log-probabilities of on-policy learners).
    pub fn log_probs(
        &self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
    ) -> Result<Vec<f32>> {
        check_dim("policy action rows", obs.nrows(), actions.nrows())?;
        check_dim("policy action width", self.cfg.act_dim, actions.ncols())?;
        let x = self.obs_tensor(obs)?;
        let a = crate::nn::mat_from_view(self.dev(), actions);
        Ok(self.dist(x).log_prob(&a).as_vec())
    }

    /// Samples actions for raw observations into `out`, as `act_batch` with `ActMode::Sample`
    /// does (the same noise drawn from `rng`), and returns their log π(a|s) as
    /// [`GaussianPolicy::log_probs`] computes it: acting and the behaviour log-probabilities in
    /// one call (CleanRL's `get_action_and_value`).
    pub fn sample_with_log_probs(
        &self,
        obs: ArrayView2<'_, f32>,
        rng: &mut dyn RngCore,
        mut out: ArrayViewMut2<'_, f32>,
    ) -> Result<Vec<f32>> {
        self.act_rows(obs, Some(rng), out.view_mut())?;
        self.log_probs(obs, out.view())
    }

    /// Mean actions for raw observations (fast path, no tape).
    pub fn mean_actions(
        &self,
        obs: ArrayView2<'_, f32>,
        out: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        self.act_rows(obs, None, out)
    }

    fn build_fast(&self) -> FastPolicy {
        FastPolicy {
            trunk: FastMlp::new(&self.trunk, &self.store),
            mean: FastMlp::new(&self.mean, &self.store),
            log_std: match &self.log_std {
                LogStd::Head(h) => Ok(FastMlp::new(h, &self.store)),
                LogStd::Param(id) => Err(self
                    .store
                    .values(*id)
                    .iter()
                    .map(|v| v.clamp(self.cfg.log_std_min, self.cfg.log_std_max))
                    .collect()),
            },
            s1: FastScratch::default(),
            s2: FastScratch::default(),
            s3: FastScratch::default(),
            x: Vec::new(),
        }
    }

    /// Fast batched act: mean, plus σ·ε when `rng` is given.
    fn act_rows(
        &self,
        obs: ArrayView2<'_, f32>,
        rng: Option<&mut dyn RngCore>,
        mut out: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        let rows = obs.nrows();
        let a = self.cfg.act_dim;
        check_dim("policy action rows", rows, out.nrows())?;
        check_dim("policy action width", a, out.ncols())?;
        let (lo, hi) = (self.cfg.log_std_min, self.cfg.log_std_max);
        self.fast.with(
            self.store.version(),
            || self.build_fast(),
            |f| -> Result<()> {
                let mut x = std::mem::take(&mut f.x);
                prepare_obs(
                    "policy",
                    obs,
                    self.cfg.obs_dim,
                    self.cfg.normalizer.as_ref(),
                    &mut x,
                )?;
                let h = f.trunk.forward(&x, rows, &mut f.s1);
                let mean = f.mean.forward(h, rows, &mut f.s2);
                for (r, mut o) in out.rows_mut().into_iter().enumerate() {
                    for (j, v) in o.iter_mut().enumerate() {
                        *v = mean[r * a + j];
                    }
                }
                if let Some(rng) = rng {
                    let ls: &[f32] = match &f.log_std {
                        Ok(head) => head.forward(h, rows, &mut f.s3),
                        Err(v) => v,
                    };
                    let per_row = f.log_std.is_ok();
                    for (r, mut o) in out.rows_mut().into_iter().enumerate() {
                        for (j, v) in o.iter_mut().enumerate() {
                            let l = if per_row { ls[r * a + j] } else { ls[j] }.clamp(lo, hi);
                            let e: f32 = rand::Rng::sample(&mut *rng, StandardNormal);
                            *v += l.exp() * e;
                        }
                    }
                }
                f.x = x;
                Ok(())
            },
        )
    }

    /// Mean and clamped log-std for one raw observation (fast path).
    pub fn mean_log_std(&self, obs: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let o = ArrayView2::from_shape((1, obs.len()), obs).map_err(|_| ModelError::Dim {
            what: "policy observation".into(),
            expected: self.cfg.obs_dim,
            got: obs.len(),
        })?;
        let t = self.obs_tensor(o)?;
        let d = self.dist(t);
        Ok((d.mean.as_vec(), d.log_std.as_vec()))
    }
}

fn to_dyn_err(e: ModelError) -> farl_core::Error {
    e.into()
}

impl Policy for GaussianPolicy {
    fn obs_dim(&self) -> usize {
        self.cfg.obs_dim
    }

    fn act_dim(&self) -> usize {
        self.cfg.act_dim
    }

    fn act(
        &self,
        obs: &[f32],
        mode: ActMode,
        rng: &mut dyn RngCore,
        act_out: &mut [f32],
    ) -> farl_core::Result<()> {
        check_dim("policy observation", self.cfg.obs_dim, obs.len()).map_err(to_dyn_err)?;
        check_dim("policy action", self.cfg.act_dim, act_out.len()).map_err(to_dyn_err)?;
        let o = ArrayView2::from_shape((1, obs.len()), obs).expect("1 x n");
        let a = ArrayViewMut2::from_shape((1, act_out.len()), act_out).expect("1 x m");
        self.act_batch(o, mode, rng, a)
    }

    fn act_batch(
        &self,
        obs: ArrayView2<'_, f32>,
        mode: ActMode,
        rng: &mut dyn RngCore,
        act_out: ArrayViewMut2<'_, f32>,
    ) -> farl_core::Result<()> {
        let rng = match mode {
            ActMode::Sample => Some(rng),
            ActMode::Mean => None,
        };
        self.act_rows(obs, rng, act_out).map_err(to_dyn_err)
    }

    fn stamp(&self) -> Option<u64> {
        Some(self.store.version())
    }

    fn boxed_clone(&self) -> Option<Box<dyn Policy>> {
        Some(Box::new(self.clone()))
    }

    fn log_prob(&self, obs: &[f32], action: &[f32]) -> Option<f32> {
        if action.len() != self.cfg.act_dim {
            return None;
        }
        let (m, ls) = self.mean_log_std(obs).ok()?;
        Some(gaussian_log_prob(&m, &ls, action))
    }
}
