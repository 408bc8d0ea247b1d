//! The world model as a planning model (for MPPI): latent encoding, one latent step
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
        let mut z = Vec::new();
        self.encode_latent_into(obs, &mut z)?;
        Ok(z)
    }

    /// [`Self::encode_latent`] into a reusable buffer.
    pub fn encode_latent_into(&self, obs: ArrayView2<'_, f32>, z: &mut Vec<f32>) -> Result<()> {
        self.fast_with(|f| f.encode(self, obs, z))
    }

    /// One planning step from latents `z` (`rows × latent`) and actions `a` (`rows × act_dim`):
    /// z′ = d(z, a), the decoded two-hot reward R(z, a) and the constraint probability C(z, a).
    pub fn latent_step(
        &self,
        z: &[f32],
        a: &[f32],
        rows: usize,
    ) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let (mut zn, mut r, mut c) = (Vec::new(), Vec::new(), Vec::new());
        self.latent_step_into(z, a, rows, &mut zn, &mut r, &mut c)?;
        Ok((zn, r, c))
    }

    /// [`Self::latent_step`] into reusable buffers (MPPI's inner loop).
    pub fn latent_step_into(
        &self,
        z: &[f32],
        a: &[f32],
        rows: usize,
        z_next: &mut Vec<f32>,
        reward: &mut Vec<f32>,
        constraint: &mut Vec<f32>,
    ) -> Result<()> {
        let (l, ad) = (self.cfg.latent, self.cfg.act_dim);
        check_dim("planning latents", rows * l, z.len())?;
        check_dim("planning actions", rows * ad, a.len())?;
        self.fast_with(|f| f.latent_step(self, z, a, rows, z_next, reward, constraint));
        Ok(())
    }

    /// Floating-point operations of the weight products of [`Self::latent_step`] on `rows`
    /// rows (dynamics, reward and constraint heads): with [`Self::latent_value_flops`], what a
    /// plan's achieved GFLOP/s is counted from.
    pub fn latent_step_flops(&self, rows: usize) -> f64 {
        let macs = self.dynamics.macs_per_row()
            + self.reward.macs_per_row()
            + self.constraint.macs_per_row();
        2.0 * (rows * macs) as f64
    }

    /// Floating-point operations of the weight products of [`Self::latent_value`] on `rows`
    /// rows (the policy prior and both Q heads).
    pub fn latent_value_flops(&self, rows: usize) -> f64 {
        let macs = self.pi.macs_per_row() + self.q.iter().map(|q| q.macs_per_row()).sum::<usize>();
        2.0 * (rows * macs) as f64
    }

    /// V(z) ≈ mean_k Q_k(z, tanh(μ_π(z))): the value of a latent under the policy prior's mean
    /// action (TD-MPC2's terminal value of a planned sequence).
    pub fn latent_value(&self, z: &[f32], rows: usize) -> Result<Vec<f32>> {
        let mut v = Vec::new();
        self.latent_value_into(z, rows, &mut v)?;
        Ok(v)
    }

    /// [`Self::latent_value`] into a reusable buffer.
    pub fn latent_value_into(&self, z: &[f32], rows: usize, v: &mut Vec<f32>) -> Result<()> {
        check_dim("planning latents", rows * self.cfg.latent, z.len())?;
        self.fast_with(|f| f.latent_value(self, z, rows, v));
        Ok(())
    }
}
