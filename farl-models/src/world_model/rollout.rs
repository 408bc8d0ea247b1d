//! The world model's inference path: frozen copies of every component with reusable buffers, so
//! a C_H rollout allocates nothing once warm, and MPPI's planning steps (hundreds of sampled
//! sequences per call) skip the tape ops' per-call weight packing and buffers.

use farl_core::{ActMode, Policy};
use ndarray::{ArrayView2, ArrayViewMut2};

use super::{concat_into, WorldModel};
use crate::error::{check_dim, ModelError, Result};
use crate::nets::{prepare_obs, prepare_plain};
use crate::nn::{FastMlp, FastScratch};

pub(crate) struct FastWorldModel {
    encoder: FastMlp,
    dynamics: FastMlp,
    decoder: FastMlp,
    constraint: FastMlp,
    reward: FastMlp,
    pi: FastMlp,
    q: [FastMlp; 2],
    scratch: FastScratch,
    x: Vec<f32>,
    z: Vec<f32>,
    za: Vec<f32>,
    a: Vec<f32>,
    s: Vec<f32>,
}

/// Never used: `Mean` actions draw no randomness, but the trait wants an RNG.
struct NoRng;
impl rand::RngCore for NoRng {
    fn next_u32(&mut self) -> u32 {
        0
    }
    fn next_u64(&mut self) -> u64 {
        0
    }
    fn fill_bytes(&mut self, dest: &mut [u8]) {
        dest.fill(0)
    }
    fn try_fill_bytes(&mut self, dest: &mut [u8]) -> std::result::Result<(), rand::Error> {
        dest.fill(0);
        Ok(())
    }
}

impl FastWorldModel {
    pub(crate) fn new(wm: &WorldModel) -> Self {
        let st = &wm.store;
        Self {
            encoder: FastMlp::new(&wm.encoder, st),
            dynamics: FastMlp::new(&wm.dynamics, st),
            decoder: FastMlp::new(&wm.decoder, st),
            constraint: FastMlp::new(&wm.constraint, st),
            reward: FastMlp::new(&wm.reward, st),
            pi: FastMlp::new(&wm.pi, st),
            q: [FastMlp::new(&wm.q[0], st), FastMlp::new(&wm.q[1], st)],
            scratch: FastScratch::default(),
            x: Vec::new(),
            z: Vec::new(),
            za: Vec::new(),
            a: Vec::new(),
            s: Vec::new(),
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub(crate) fn constraint_rollout(
        &mut self,
        wm: &WorldModel,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
        policy: Option<&dyn Policy>,
        horizon: usize,
        gamma_risk: f32,
        out: &mut [f32],
    ) -> Result<()> {
        let cfg = &wm.cfg;
        let rows = obs.nrows();
        let (od, ad, l) = (cfg.obs_dim, cfg.act_dim, cfg.latent);
        check_dim("C_H action rows", rows, actions.nrows())?;
        check_dim("C_H output length", rows, out.len())?;
        if horizon == 0 {
            return Err(ModelError::Config("C_H horizon must be ≥ 1".into()));
        }
        prepare_obs("C_H", obs, od, cfg.normalizer.as_ref(), &mut self.x)?;
        prepare_plain("C_H actions", actions, ad, &mut self.a)?;
        let z = self.encoder.forward(&self.x, rows, &mut self.scratch);
        self.z.clear();
        self.z.extend_from_slice(z);
        out.fill(0.0);
        let mut weight = 1.0f32;
        for i in 0..horizon {
            concat_into(&self.z, l, &self.a, ad, &mut self.za);
            let logits = self.constraint.forward(&self.za, rows, &mut self.scratch);
            for (o, &lg) in out.iter_mut().zip(logits) {
                *o += weight * (1.0 / (1.0 + (-lg).exp()));
            }
            weight *= gamma_risk;
            if i + 1 == horizon {
                break;
            }
            let zn = self.dynamics.forward(&self.za, rows, &mut self.scratch);
            self.z.clear();
            self.z.extend_from_slice(zn);
            let policy = policy.expect("multi-step rollouts have a policy");
            // a_{i+1} = π_task(S(z_{i+1})), the decoder output mapped back to raw observations.
            let s = self.decoder.forward(&self.z, rows, &mut self.scratch);
            self.s.clear();
            self.s.extend_from_slice(s);
            if let Some(n) = &cfg.normalizer {
                for row in self.s.chunks_exact_mut(od) {
                    for ((v, m), sd) in row.iter_mut().zip(&n.mean).zip(&n.std) {
                        *v = *v * sd + m;
                    }
                }
            }
            let sv = ArrayView2::from_shape((rows, od), &self.s[..]).expect("rows x obs");
            let av = ArrayViewMut2::from_shape((rows, ad), &mut self.a[..]).expect("rows x act");
            policy
                .act_batch(sv, ActMode::Mean, &mut NoRng, av)
                .map_err(|e| ModelError::Data {
                    what: "C_H rollout".into(),
                    reason: format!("task policy failed: {e}"),
                })?;
        }
        Ok(())
    }

    pub(crate) fn reconstruct(
        &mut self,
        wm: &WorldModel,
        obs: ArrayView2<'_, f32>,
    ) -> Result<Vec<f32>> {
        let cfg = &wm.cfg;
        let rows = obs.nrows();
        prepare_obs(
            "reconstruct",
            obs,
            cfg.obs_dim,
            cfg.normalizer.as_ref(),
            &mut self.x,
        )?;
        let z = self
            .encoder
            .forward(&self.x, rows, &mut self.scratch)
            .to_vec();
        let mut s = self.decoder.forward(&z, rows, &mut self.scratch).to_vec();
        if let Some(n) = &cfg.normalizer {
            for row in s.chunks_exact_mut(cfg.obs_dim) {
                for ((v, m), sd) in row.iter_mut().zip(&n.mean).zip(&n.std) {
                    *v = *v * sd + m;
                }
            }
        }
        Ok(s)
    }

    /// z = h(s), row-major `rows × latent`, into `z`.
    pub(crate) fn encode(
        &mut self,
        wm: &WorldModel,
        obs: ArrayView2<'_, f32>,
        z: &mut Vec<f32>,
    ) -> Result<()> {
        let cfg = &wm.cfg;
        prepare_obs(
            "planning",
            obs,
            cfg.obs_dim,
            cfg.normalizer.as_ref(),
            &mut self.x,
        )?;
        z.clear();
        z.extend_from_slice(
            self.encoder
                .forward(&self.x, obs.nrows(), &mut self.scratch),
        );
        Ok(())
    }

    /// z′, decoded reward and constraint probability of one latent step, into the caller's
    /// buffers (MPPI reuses them across its iterations); see [`WorldModel::latent_step`].
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn latent_step(
        &mut self,
        wm: &WorldModel,
        z: &[f32],
        a: &[f32],
        rows: usize,
        z_next: &mut Vec<f32>,
        reward: &mut Vec<f32>,
        constraint: &mut Vec<f32>,
    ) {
        let (l, ad) = (wm.cfg.latent, wm.cfg.act_dim);
        concat_into(z, l, a, ad, &mut self.za);
        z_next.clear();
        z_next.extend_from_slice(self.dynamics.forward(&self.za, rows, &mut self.scratch));
        let th = &wm.cfg.two_hot;
        reward.clear();
        reward.extend(
            self.reward
                .forward(&self.za, rows, &mut self.scratch)
                .chunks_exact(th.bins)
                .map(|b| th.decode_logits(b)),
        );
        constraint.clear();
        constraint.extend(
            self.constraint
                .forward(&self.za, rows, &mut self.scratch)
                .iter()
                .map(|&lg| 1.0 / (1.0 + (-lg).exp())),
        );
    }

    /// mean_k Q_k(z, tanh(μ_π(z))) into `v`; see [`WorldModel::latent_value`].
    pub(crate) fn latent_value(
        &mut self,
        wm: &WorldModel,
        z: &[f32],
        rows: usize,
        v: &mut Vec<f32>,
    ) {
        let (l, ad) = (wm.cfg.latent, wm.cfg.act_dim);
        let pi = self.pi.forward(z, rows, &mut self.scratch);
        self.a.clear();
        for r in 0..rows {
            self.a
                .extend(pi[r * 2 * ad..r * 2 * ad + ad].iter().map(|m| m.tanh()));
        }
        concat_into(z, l, &self.a, ad, &mut self.za);
        let th = &wm.cfg.two_hot;
        v.clear();
        v.resize(rows, 0.0);
        for q in &self.q {
            let logits = q.forward(&self.za, rows, &mut self.scratch);
            for (o, b) in v.iter_mut().zip(logits.chunks_exact(th.bins)) {
                *o += 0.5 * th.decode_logits(b);
            }
        }
    }
}
