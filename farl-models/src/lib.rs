//! farl-models: networks for farl in dfdx 0.13 (CPU), with runtime sizes.
//!
//! Writing a custom loss and taking an optimiser step (here the PPO-clip loss of an online
//! update; `obs`, `actions`, `old_logp` and `adv` are batch data):
//!
//! ```
//! use dfdx::prelude::*;
//! use farl_models::nn::{mat, trace, Adam, AdamConfig};
//! use farl_models::{GaussianPolicy, GaussianPolicyConfig};
//!
//! let mut pi = GaussianPolicy::new(GaussianPolicyConfig::new(4, 2), 7);
//! let mut adam = Adam::new(AdamConfig::default().lr(3e-4).clip(0.5));
//! let dev = pi.dev().clone();
//! let (b, clip) = (8, 0.2f32);
//! let obs = pi.obs_tensor(ndarray::Array2::<f32>::ones((b, 4)).view()).unwrap();
//! let actions = mat(&dev, b, 2, vec![0.1; b * 2]);
//! let old_logp = mat(&dev, b, 1, vec![-1.0; b]);
//! let adv = mat(&dev, b, 1, vec![1.0; b]);
//!
//! // Forward with a tape on the input; everything downstream is recorded.
//! let dist = pi.dist(trace(obs));
//! let logp = dist.log_prob(&actions); // (b, 1), differentiable
//! let ratio = (logp - old_logp).exp();
//! let surr1 = ratio.with_empty_tape() * adv.clone();
//! let surr2 = ratio.clamp(1.0 - clip, 1.0 + clip) * adv;
//! let loss = -surr1.minimum(surr2).mean();
//! let mut grads = loss.backward();
//! let stats = adam.step(pi.store_mut(), &mut grads);
//! assert!(stats.grad_norm.is_finite());
//! ```
//!
//! Layout: [`nn`] (layers, fused tape ops, parameter store, Adam, fast inference copies),
//! [`dist`] (diagonal and tanh-squashed Gaussians), [`nets`] (policy, value/Q, Q-safe, dynamics
//! ensemble), [`world_model`] (the failure-predicting TD-MPC2-style model) and
//! [`checkpoint`] (one-file save/load with a shape header).

#![warn(missing_docs)]

pub mod checkpoint;
pub mod dist;
pub mod error;
pub mod nets;
pub mod nn;
pub mod world_model;

pub use checkpoint::Checkpoint;
pub use error::{ModelError, Result};
pub use nets::{
    DynamicsEnsemble, DynamicsEnsembleConfig, GaussianPolicy, GaussianPolicyConfig, QNet,
    QNetConfig, QSafeNet, ValueNet, ValueNetConfig,
};

pub use world_model::{
    ensemble_constraint_rollout_into, ConstraintLoss, SequenceBatch, SequenceSampler, WorldModel,
    WorldModelConfig,
};

/// Referenced by the facade so the linker keeps this crate. farl-models registers no
/// plugins; the world-model critic is registered in farl-algos.
pub fn link() {}
