//! The world model as a planning model (for MPPI, DESIGN §5.4): latent encoding, one latent step
//! with its predicted reward and constraint probability, and the value of a latent under the
//! policy prior, over whole batches of sampled sequences, on the frozen inference copies.

use ndarray::ArrayView2;

use super::WorldModel;
use crate::error::{check_dim, Result};

impl WorldModel {
    /// Latent width.
    pub fn latent_dim(&self) -> usize {
        self.cfg.latent
    }

    /// z = h(s) for raw observations, row-major `rows × latent`.
    pub fn encode_latent(&self, obs: ArrayView2<'_, f32>) -> Result<Vec<f32>> {
        self.fast_with(|f| f.encode(self, obs))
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
        Ok(self.fast_with(|f| f.latent_step(self, z, a, rows)))
    }

    /// V(z) ≈ mean_k Q_k(z, tanh(μ_π(z))): the value of a latent under the policy prior's mean
    /// action (TD-MPC2's terminal value of a planned sequence).
    pub fn latent_value(&self, z: &[f32], rows: usize) -> Result<Vec<f32>> {
        check_dim("planning latents", rows * self.cfg.latent, z.len())?;
        Ok(self.fast_with(|f| f.latent_value(self, z, rows)))
    }
}
