//! Value networks: V(s) (Uni-O4's value, PPO's critic, cost critics), Q(s, a) with any number of
//! members (single, twin, ensemble), and Recovery RL's twin Q-safe net with sigmoid
//! outputs.

use dfdx::prelude::*;
use farl_core::ObsNormalizer;
use ndarray::ArrayView2;
use serde::{Deserialize, Serialize};

use super::{concat_rows, prepare_obs, prepare_plain, FastCache};
use crate::error::{check_dim, ModelError, Result};
use crate::nn::{Activation, Dev, FastMlp, FastScratch, Init, Mat, Mlp, ParamStore};

/// Sizes of a [`ValueNet`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValueNetConfig {
    /// Observation width.
    pub obs_dim: usize,
    /// Hidden widths.
    pub hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: Activation,
    /// Normalises raw observations.
    pub normalizer: Option<ObsNormalizer>,
}

impl ValueNetConfig {
    /// Defaults: 3×256 ReLU.
    pub fn new(obs_dim: usize) -> Self {
        Self {
            obs_dim,
            hidden: vec![256, 256, 256],
            activation: Activation::Relu,
            normalizer: None,
        }
    }

    /// Sets the hidden widths.
    pub fn hidden(mut self, hidden: &[usize]) -> Self {
        self.hidden = hidden.to_vec();
        self
    }

    /// Sets the observation normaliser.
    pub fn normalizer(mut self, n: ObsNormalizer) -> Self {
        self.normalizer = Some(n);
        self
    }
}

#[allow(clippy::too_many_arguments)]
fn build_mlp(
    store: &mut ParamStore,
    name: &str,
    in_dim: usize,
    hidden: &[usize],
    act: Activation,
    out: usize,
    out_act: Activation,
    rng: &mut farl_core::rng::FarlRng,
) -> Result<Mlp> {
    if in_dim == 0 || hidden.is_empty() || hidden.contains(&0) {
        return Err(ModelError::Config(format!(
            "{name}: needs inputs and non-empty, non-zero hidden widths"
        )));
    }
    let mut b = Mlp::builder(in_dim);
    for &h in hidden {
        b = b.hidden(h, act);
    }
    b.out(out, out_act)
        .init(Init::default())
        .out_gain(1.0)
        .build(store, name, rng)
}

fn check_norm(n: &Option<ObsNormalizer>, dim: usize) -> Result<()> {
    if let Some(n) = n {
        check_dim("normaliser mean", dim, n.mean.len())?;
        check_dim("normaliser std", dim, n.std.len())?;
    }
    Ok(())
}

/// V(s): an MLP with one output.
#[derive(Clone)]
pub struct ValueNet {
    cfg: ValueNetConfig,
    store: ParamStore,
    mlp: Mlp,
    fast: FastCache<(FastMlp, FastScratch, Vec<f32>)>,
}

impl ValueNet {
    /// Builds a seeded value network.
    pub fn new(cfg: ValueNetConfig, seed: u64) -> Result<Self> {
        check_norm(&cfg.normalizer, cfg.obs_dim)?;
        let mut rng = farl_core::rng::rng_from_seed(seed);
        let mut store = ParamStore::new();
        let mlp = build_mlp(
            &mut store,
            "v",
            cfg.obs_dim,
            &cfg.hidden,
            cfg.activation,
            1,
            Activation::Identity,
            &mut rng,
        )?;
        Ok(Self {
            cfg,
            store,
            mlp,
            fast: FastCache::new(),
        })
    }

    /// The config.
    pub fn config(&self) -> &ValueNetConfig {
        &self.cfg
    }
    /// The parameters.
    pub fn store(&self) -> &ParamStore {
        &self.store
    }
    /// The parameters, mutably.
    pub fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }
    /// The device.
    pub fn dev(&self) -> &Dev {
        self.store.dev()
    }

    /// Raw observations → normalised input matrix.
    pub fn obs_tensor(&self, obs: ArrayView2<'_, f32>) -> Result<Mat> {
        let mut v = Vec::new();
        prepare_obs(
            "value",
            obs,
            self.cfg.obs_dim,
            self.cfg.normalizer.as_ref(),
            &mut v,
        )?;
        Ok(self
            .dev()
            .tensor_from_vec(v, (obs.nrows(), self.cfg.obs_dim)))
    }

    /// V for normalised inputs, `(rows, 1)`.
    pub fn forward<T: Tape<f32, Dev>>(&self, x: Mat<T>) -> Mat<T> {
        self.mlp.forward(&self.store, x)
    }

    /// V for raw observations (fast path), one value per row.
    pub fn predict(&self, obs: ArrayView2<'_, f32>) -> Result<Vec<f32>> {
        let rows = obs.nrows();
        self.fast.with(
            self.store.version(),
            || {
                (
                    FastMlp::new(&self.mlp, &self.store),
                    FastScratch::default(),
                    Vec::new(),
                )
            },
            |(m, s, x)| {
                prepare_obs(
                    "value",
                    obs,
                    self.cfg.obs_dim,
                    self.cfg.normalizer.as_ref(),
                    x,
                )?;
                Ok(m.forward(x, rows, s).to_vec())
            },
        )
    }
}

/// Sizes of a [`QNet`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QNetConfig {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Hidden widths of each member.
    pub hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: Activation,
    /// Number of members (1 = single Q, 2 = twin, more = ensemble).
    pub members: usize,
    /// Output activation (`Identity` for Q-values, `Sigmoid` for Q-safe probabilities).
    pub out_activation: Activation,
    /// Normalises raw observations (actions are used as given).
    pub normalizer: Option<ObsNormalizer>,
}

impl QNetConfig {
    /// Defaults: 2×256 ReLU, twin.
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            hidden: vec![256, 256],
            activation: Activation::Relu,
            members: 2,
            out_activation: Activation::Identity,
            normalizer: None,
        }
    }

    /// Sets the hidden widths.
    pub fn hidden(mut self, hidden: &[usize]) -> Self {
        self.hidden = hidden.to_vec();
        self
    }

    /// Sets the number of members.
    pub fn members(mut self, n: usize) -> Self {
        self.members = n;
        self
    }

    /// Sets the observation normaliser.
    pub fn normalizer(mut self, n: ObsNormalizer) -> Self {
        self.normalizer = Some(n);
        self
    }
}

/// Inference copies of the members with their buffers.
type QFast = (Vec<FastMlp>, FastScratch, Vec<f32>, Vec<f32>);

/// Q(s, a) with `members` independent heads over the input `[s | a]`. `clone()` gives a target
/// network; update it with [`ParamStore::polyak_from`](crate::nn::ParamStore::polyak_from).
#[derive(Clone)]
pub struct QNet {
    cfg: QNetConfig,
    store: ParamStore,
    members: Vec<Mlp>,
    fast: FastCache<QFast>,
}

impl QNet {
    /// Builds a seeded Q network.
    pub fn new(cfg: QNetConfig, seed: u64) -> Result<Self> {
        let max = crate::nn::params::MAX_LAYER_WIDTH;
        if cfg.members == 0 || !(1..=max).contains(&cfg.act_dim) || cfg.obs_dim > max {
            return Err(ModelError::Config(format!(
                "Q net needs members ≥ 1 and obs_dim, act_dim in 1..={max}"
            )));
        }
        check_norm(&cfg.normalizer, cfg.obs_dim)?;
        let mut rng = farl_core::rng::rng_from_seed(seed);
        let mut store = ParamStore::new();
        let members = (0..cfg.members)
            .map(|i| {
                build_mlp(
                    &mut store,
                    &format!("q{i}"),
                    cfg.obs_dim + cfg.act_dim,
                    &cfg.hidden,
                    cfg.activation,
                    1,
                    cfg.out_activation,
                    &mut rng,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg,
            store,
            members,
            fast: FastCache::new(),
        })
    }

    /// The config.
    pub fn config(&self) -> &QNetConfig {
        &self.cfg
    }
    /// The parameters.
    pub fn store(&self) -> &ParamStore {
        &self.store
    }
    /// The parameters, mutably.
    pub fn store_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }
    /// The device.
    pub fn dev(&self) -> &Dev {
        self.store.dev()
    }
    /// Number of members.
    pub fn num_members(&self) -> usize {
        self.members.len()
    }

    /// Raw observations and actions → the normalised `[s | a]` input matrix.
    pub fn input_tensor(
        &self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
    ) -> Result<Mat> {
        check_dim("Q action rows", obs.nrows(), actions.nrows())?;
        let (mut o, mut a, mut x) = (Vec::new(), Vec::new(), Vec::new());
        prepare_obs(
            "Q",
            obs,
            self.cfg.obs_dim,
            self.cfg.normalizer.as_ref(),
            &mut o,
        )?;
        prepare_plain("Q actions", actions, self.cfg.act_dim, &mut a)?;
        concat_rows(&o, self.cfg.obs_dim, &a, self.cfg.act_dim, &mut x);
        Ok(self
            .dev()
            .tensor_from_vec(x, (obs.nrows(), self.cfg.obs_dim + self.cfg.act_dim)))
    }

    /// One `(rows, 1)` output per member for the input `[s | a]`. The tape of `x` goes to the last
    /// member; the others get empty tapes on the same tensor, so summing the member losses merges
    /// everything back.
    pub fn forward_all<T: Tape<f32, Dev>>(&self, x: Mat<T>) -> Vec<Mat<T>> {
        let n = self.members.len();
        let mut out = Vec::with_capacity(n);
        for m in &self.members[..n - 1] {
            out.push(m.forward(&self.store, x.with_empty_tape()));
        }
        out.push(self.members[n - 1].forward(&self.store, x));
        out
    }

    /// Member `i` alone.
    pub fn forward_member<T: Tape<f32, Dev>>(&self, i: usize, x: Mat<T>) -> Mat<T> {
        self.members[i].forward(&self.store, x)
    }

    /// Every member's output for raw inputs (fast path): `out[m][row]`.
    pub fn predict_all(
        &self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
    ) -> Result<Vec<Vec<f32>>> {
        let rows = obs.nrows();
        check_dim("Q action rows", rows, actions.nrows())?;
        let (od, ad) = (self.cfg.obs_dim, self.cfg.act_dim);
        let norm = self.cfg.normalizer.as_ref();
        self.fast.with(
            self.store.version(),
            || {
                let m = self
                    .members
                    .iter()
                    .map(|m| FastMlp::new(m, &self.store))
                    .collect();
                (m, FastScratch::default(), Vec::new(), Vec::new())
            },
            |(ms, s, o, x)| {
                prepare_obs("Q", obs, od, norm, o)?;
                let mut a = Vec::new();
                prepare_plain("Q actions", actions, ad, &mut a)?;
                concat_rows(o, od, &a, ad, x);
                Ok(ms.iter().map(|m| m.forward(x, rows, s).to_vec()).collect())
            },
        )
    }

    /// Minimum over members per row (the pessimistic twin-Q estimate).
    pub fn predict_min(
        &self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
    ) -> Result<Vec<f32>> {
        Ok(reduce(self.predict_all(obs, actions)?, f32::min))
    }

    /// Maximum over members per row.
    pub fn predict_max(
        &self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
    ) -> Result<Vec<f32>> {
        Ok(reduce(self.predict_all(obs, actions)?, f32::max))
    }
}

fn reduce(all: Vec<Vec<f32>>, f: fn(f32, f32) -> f32) -> Vec<f32> {
    let mut it = all.into_iter();
    let first = it.next().unwrap_or_default();
    it.fold(first, |acc, m| {
        acc.into_iter().zip(m).map(|(a, b)| f(a, b)).collect()
    })
}

/// Recovery RL's Q-safe: a twin [`QNet`] (256 wide) with sigmoid outputs estimating the discounted
/// probability of a future constraint violation; the risk is the max of the two.
/// Its TD target c + (1 − c)·γ_safe·max Q'(s′, a′) is built by the critic in farl-algos.
#[derive(Clone)]
pub struct QSafeNet {
    /// The twin network (public so losses can use `forward_all`).
    pub q: QNet,
}

impl QSafeNet {
    /// Q-safe config: twin, sigmoid outputs, 2×256 ReLU.
    pub fn config(obs_dim: usize, act_dim: usize) -> QNetConfig {
        QNetConfig {
            out_activation: Activation::Sigmoid,
            ..QNetConfig::new(obs_dim, act_dim)
        }
    }

    /// Builds a seeded Q-safe net from a config whose output is a sigmoid.
    pub fn new(cfg: QNetConfig, seed: u64) -> Result<Self> {
        if cfg.out_activation != Activation::Sigmoid {
            return Err(ModelError::Config(
                "Q-safe outputs must be sigmoid probabilities".into(),
            ));
        }
        Ok(Self {
            q: QNet::new(cfg, seed)?,
        })
    }

    /// Risk per row: the max over members, in [0, 1].
    pub fn risk(&self, obs: ArrayView2<'_, f32>, actions: ArrayView2<'_, f32>) -> Result<Vec<f32>> {
        self.q.predict_max(obs, actions)
    }
}
