//! The world model as a planning model (for MPPI, DESIGN §5.4): latent encoding, one latent step
//! with its predicted reward and constraint probability, and the value of a latent under the
//! policy prior. Tape-free forwards over whole batches of sampled sequences.

use dfdx::prelude::*;
use ndarray::ArrayView2;

use super::WorldModel;
use crate::error::{check_dim, Result};
use crate::nets::{concat_rows, prepare_obs};

impl WorldModel {
    /// Latent width.
    pub fn latent_dim(&self) -> usize {
        self.cfg.latent
    }

    /// z = h(s) for raw observations, row-major `rows × latent`.
    pub fn encode_latent(&self, obs: ArrayView2<'_, f32>) -> Result<Vec<f32>> {
        let mut x = Vec::new();
        prepare_obs(
            "planning",
            obs,
            self.cfg.obs_dim,
            self.cfg.normalizer.as_ref(),
            &mut x,
        )?;
        let t = self
            .dev()
            .tensor_from_vec(x, (obs.nrows(), self.cfg.obs_dim));
        Ok(self.encoder.forward(&self.store, t).as_vec())
    }

    /// One planning step from latents `z` (`rows × latent`) and actions `a` (`rows × act_dim`):
    /// z′ = d(z, a), the decoded two-hot reward R(z, a) and the constraint probability C(z, a).
    pub fn latent_step(
        &self,
        z: &[f32],
        a: &[f32],
        rows: usize,
    ) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let (l, ad) = (self.cfg.latent, self.cfg.act_dim);
        check_dim("planning latents", rows * l, z.len())?;
        check_dim("planning actions", rows * ad, a.len())?;
        let mut za = Vec::new();
        concat_rows(z, l, a, ad, &mut za);
        let x = self.dev().tensor_from_vec(za, (rows, l + ad));
        let z_next = self.dynamics.forward(&self.store, x.clone()).as_vec();
        let bins = self.cfg.two_hot.bins;
        let logits = self.reward.forward(&self.store, x.clone()).as_vec();
        let reward = logits
            .chunks_exact(bins)
            .map(|b| self.cfg.two_hot.decode_logits(b))
            .collect();
        let c = self.constraint.forward(&self.store, x).as_vec();
        let constraint = c.iter().map(|&lg| 1.0 / (1.0 + (-lg).exp())).collect();
        Ok((z_next, reward, constraint))
    }

    /// V(z) ≈ mean_k Q_k(z, tanh(μ_π(z))): the value of a latent under the policy prior's mean
    /// action (TD-MPC2's terminal value of a planned sequence).
    pub fn latent_value(&self, z: &[f32], rows: usize) -> Result<Vec<f32>> {
        let (l, ad) = (self.cfg.latent, self.cfg.act_dim);
        check_dim("planning latents", rows * l, z.len())?;
        let zt = self.dev().tensor_from_vec(z.to_vec(), (rows, l));
        let pi = self.pi.forward(&self.store, zt).as_vec();
        let mut a = Vec::with_capacity(rows * ad);
        for r in 0..rows {
            a.extend(pi[r * 2 * ad..r * 2 * ad + ad].iter().map(|m| m.tanh()));
        }
        let mut za = Vec::new();
        concat_rows(z, l, &a, ad, &mut za);
        let x = self.dev().tensor_from_vec(za, (rows, l + ad));
        let bins = self.cfg.two_hot.bins;
        let mut v = vec![0.0f32; rows];
        for q in &self.q {
            let logits = q.forward(&self.store, x.clone()).as_vec();
            for (o, b) in v.iter_mut().zip(logits.chunks_exact(bins)) {
                *o += 0.5 * self.cfg.two_hot.decode_logits(b);
            }
        }
        Ok(v)
    }
}
