//! A dynamics-model ensemble for Uni-O4's off-policy evaluation: each member maps
//! `[s | a]` to the normalised state change and the reward, trained by MSE on its own bootstrap
//! resample of each batch, so members disagree where data is thin.

use dfdx::prelude::*;
use farl_core::ObsNormalizer;
use ndarray::{ArrayView1, ArrayView2};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::{concat_rows, prepare_obs, prepare_plain};
use crate::error::{check_dim, ModelError, Result};
use crate::nn::{
    trace, Activation, Adam, AdamConfig, Dev, FastMlp, FastScratch, Init, Mlp, ParamId, ParamStore,
};

/// Sizes and training options of a [`DynamicsEnsemble`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynamicsEnsembleConfig {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Members.
    pub members: usize,
    /// Hidden widths.
    pub hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: Activation,
    /// Optimiser.
    pub adam: AdamConfig,
    /// Normalises observations (inputs) and scales state deltas (outputs).
    pub normalizer: Option<ObsNormalizer>,
}

impl DynamicsEnsembleConfig {
    /// Defaults: 5 members of 3×200 ReLU (MOPO-style), Adam 1e-3.
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            members: 5,
            hidden: vec![200, 200, 200],
            activation: Activation::Relu,
            adam: AdamConfig::default().lr(1e-3),
            normalizer: None,
        }
    }
}

/// Ensemble of deterministic `(Δs, r)` predictors.
#[derive(Clone)]
pub struct DynamicsEnsemble {
    cfg: DynamicsEnsembleConfig,
    store: ParamStore,
    members: Vec<Mlp>,
    member_params: Vec<Vec<ParamId>>,
    adams: Vec<Adam>,
    rng: farl_core::rng::FarlRng,
}

impl DynamicsEnsemble {
    /// Builds a seeded ensemble.
    pub fn new(cfg: DynamicsEnsembleConfig, seed: u64) -> Result<Self> {
        let max = crate::nn::params::MAX_LAYER_WIDTH;
        if cfg.members == 0
            || cfg.hidden.is_empty()
            || !(1..=max).contains(&cfg.obs_dim)
            || !(1..=max).contains(&cfg.act_dim)
        {
            return Err(ModelError::Config(
                "dynamics ensemble needs members, hidden layers and sizes".into(),
            ));
        }
        let mut rng = farl_core::rng::rng_from_seed(seed);
        let mut store = ParamStore::new();
        let mut members = Vec::new();
        for i in 0..cfg.members {
            let mut b = Mlp::builder(cfg.obs_dim + cfg.act_dim);
            for &h in &cfg.hidden {
                b = b.hidden(h, cfg.activation);
            }
            members.push(
                b.out(cfg.obs_dim + 1, Activation::Identity)
                    .init(Init::default())
                    .out_gain(1.0)
                    .build(&mut store, &format!("dyn{i}"), &mut rng)?,
            );
        }
        let member_params = members.iter().map(|m| m.params()).collect();
        let adams = (0..cfg.members).map(|_| Adam::new(cfg.adam)).collect();
        Ok(Self {
            cfg,
            store,
            members,
            member_params,
            adams,
            rng: farl_core::rng::rng_from_seed(farl_core::rng::derive_seed(seed, 1)),
        })
    }

    /// The config.
    pub fn config(&self) -> &DynamicsEnsembleConfig {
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
    /// Number of members.
    pub fn num_members(&self) -> usize {
        self.members.len()
    }
    fn dev(&self) -> &Dev {
        self.store.dev()
    }

    fn std_of(&self, j: usize) -> f32 {
        self.cfg.normalizer.as_ref().map_or(1.0, |n| n.std[j])
    }

    /// One gradient step per member on a batch of transitions; returns the mean MSE.
    pub fn train_step(
        &mut self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
        next_obs: ArrayView2<'_, f32>,
        rewards: ArrayView1<'_, f32>,
    ) -> Result<f32> {
        let rows = obs.nrows();
        let (od, ad) = (self.cfg.obs_dim, self.cfg.act_dim);
        for (what, n) in [
            ("actions", actions.nrows()),
            ("next_obs", next_obs.nrows()),
            ("rewards", rewards.len()),
        ] {
            check_dim(&format!("dynamics {what} rows"), rows, n)?;
        }
        let (mut o, mut a, mut no, mut x) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        prepare_obs("dynamics", obs, od, self.cfg.normalizer.as_ref(), &mut o)?;
        prepare_plain("dynamics actions", actions, ad, &mut a)?;
        prepare_plain("dynamics next_obs", next_obs, od, &mut no)?;
        concat_rows(&o, od, &a, ad, &mut x);
        // Targets: Δs scaled by the observation std, and the reward.
        let mut y = Vec::with_capacity(rows * (od + 1));
        for r in 0..rows {
            for j in 0..od {
                y.push((next_obs[(r, j)] - obs[(r, j)]) / self.std_of(j));
            }
            y.push(rewards[r]);
        }
        let mut total = 0.0;
        for m in 0..self.members.len() {
            let idx: Vec<usize> = (0..rows).map(|_| self.rng.gen_range(0..rows)).collect();
            let xb: Vec<f32> = idx
                .iter()
                .flat_map(|&i| x[i * (od + ad)..(i + 1) * (od + ad)].iter().copied())
                .collect();
            let yb: Vec<f32> = idx
                .iter()
                .flat_map(|&i| y[i * (od + 1)..(i + 1) * (od + 1)].iter().copied())
                .collect();
            let xt = self.dev().tensor_from_vec(xb, (rows, od + ad));
            let yt = self.dev().tensor_from_vec(yb, (rows, od + 1));
            let pred = self.members[m].forward(&self.store, trace(xt));
            let loss = (pred - yt).square().mean();
            total += loss.array();
            let mut grads = loss.backward();
            self.adams[m].step_params(&mut self.store, &mut grads, &self.member_params[m]);
        }
        Ok(total / self.members.len() as f32)
    }

    /// Predicted next observations and rewards of member `member` for raw inputs.
    pub fn predict(
        &self,
        member: usize,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        if member >= self.members.len() {
            return Err(ModelError::Config(format!("no dynamics member {member}")));
        }
        let rows = obs.nrows();
        let (od, ad) = (self.cfg.obs_dim, self.cfg.act_dim);
        check_dim("dynamics action rows", rows, actions.nrows())?;
        let (mut o, mut a, mut x) = (Vec::new(), Vec::new(), Vec::new());
        prepare_obs("dynamics", obs, od, self.cfg.normalizer.as_ref(), &mut o)?;
        prepare_plain("dynamics actions", actions, ad, &mut a)?;
        concat_rows(&o, od, &a, ad, &mut x);
        let fast = FastMlp::new(&self.members[member], &self.store);
        let mut s = FastScratch::default();
        let out = fast.forward(&x, rows, &mut s);
        let mut next = Vec::with_capacity(rows * od);
        let mut rew = Vec::with_capacity(rows);
        for r in 0..rows {
            for j in 0..od {
                next.push(obs[(r, j)] + out[r * (od + 1) + j] * self.std_of(j));
            }
            rew.push(out[r * (od + 1) + od]);
        }
        Ok((next, rew))
    }
}
