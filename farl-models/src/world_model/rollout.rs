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
    /// Decoded states and policy actions of every ensemble member, stacked (kept by the lead
    /// member of [`ensemble_constraint_rollout`]).
    stack_s: Vec<f32>,
    stack_a: Vec<f32>,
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
            stack_s: Vec::new(),
            stack_a: Vec::new(),
        }
    }

    /// First step of a C_H rollout: z_0 = h(s) and a_0 = the proposed actions.
    fn rollout_begin(
        &mut self,
        wm: &WorldModel,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
    ) -> Result<()> {
        let cfg = &wm.cfg;
        prepare_obs(
            "C_H",
            obs,
            cfg.obs_dim,
            cfg.normalizer.as_ref(),
            &mut self.x,
        )?;
        prepare_plain("C_H actions", actions, cfg.act_dim, &mut self.a)?;
        let z = self
            .encoder
            .forward(&self.x, obs.nrows(), &mut self.scratch);
        self.z.clear();
        self.z.extend_from_slice(z);
        Ok(())
    }

    /// out += weight · C(z_i, a_i). Leaves (z_i, a_i) in `za` for [`Self::rollout_advance`].
    fn rollout_score(&mut self, wm: &WorldModel, rows: usize, weight: f32, out: &mut [f32]) {
        concat_into(
            &self.z,
            wm.cfg.latent,
            &self.a,
            wm.cfg.act_dim,
            &mut self.za,
        );
        let logits = self.constraint.forward(&self.za, rows, &mut self.scratch);
        for (o, &lg) in out.iter_mut().zip(logits) {
            *o += weight * (1.0 / (1.0 + (-lg).exp()));
        }
    }

    /// z_{i+1} = d(z_i, a_i), and S(z_{i+1}) mapped back to raw observations into `states`
    /// (`rows × obs_dim`), where the task policy picks a_{i+1}.
    fn rollout_advance(&mut self, wm: &WorldModel, rows: usize, states: &mut [f32]) {
        let zn = self.dynamics.forward(&self.za, rows, &mut self.scratch);
        self.z.clear();
        self.z.extend_from_slice(zn);
        let s = self.decoder.forward(&self.z, rows, &mut self.scratch);
        states.copy_from_slice(s);
        if let Some(n) = &wm.cfg.normalizer {
            for row in states.chunks_exact_mut(wm.cfg.obs_dim) {
                for ((v, m), sd) in row.iter_mut().zip(&n.mean).zip(&n.std) {
                    *v = *v * sd + m;
                }
            }
        }
    }

    fn rollout_set_actions(&mut self, actions: &[f32]) {
        self.a.clear();
        self.a.extend_from_slice(actions);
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

/// C_H averaged over `members` (one model: the paper's C_H). Every member rolls its own latent
/// state from (s, a); at each later step the task policy acts once on all members' decoded states
/// stacked (`members.len() · rows` rows), so an ensemble costs one policy call per step, not one
/// per member. `policy` `None` allows only `horizon` 1 (the one-step C(h(s), a)).
#[allow(clippy::too_many_arguments)]
pub(crate) fn ensemble_constraint_rollout(
    members: &[WorldModel],
    obs: ArrayView2<'_, f32>,
    actions: ArrayView2<'_, f32>,
    policy: Option<&dyn Policy>,
    horizon: usize,
    gamma_risk: f32,
    out: &mut [f32],
) -> Result<()> {
    let Some(lead) = members.first() else {
        return Err(ModelError::Config(
            "C_H needs at least one world model".into(),
        ));
    };
    let rows = obs.nrows();
    let (od, ad) = (lead.cfg.obs_dim, lead.cfg.act_dim);
    for m in members {
        check_dim("ensemble member obs width", od, m.cfg.obs_dim)?;
        check_dim("ensemble member action width", ad, m.cfg.act_dim)?;
    }
    check_dim("C_H action rows", rows, actions.nrows())?;
    check_dim("C_H output length", rows, out.len())?;
    if horizon == 0 {
        return Err(ModelError::Config("C_H horizon must be ≥ 1".into()));
    }
    if horizon > 1 && policy.is_none() {
        return Err(ModelError::Config(
            "a multi-step C_H rollout needs a task policy".into(),
        ));
    }
    if rows == 0 {
        return Ok(());
    }
    // Every member's inference copy is held for the whole rollout (it carries the latent
    // state between steps); the stacked buffers live in the lead member's copy between calls
    // (no allocation once warm).
    let mut copies: Vec<FastWorldModel> = members.iter().map(|m| m.fast_take()).collect();
    let result = rollout_with(
        members,
        &mut copies,
        obs,
        actions,
        policy,
        horizon,
        gamma_risk,
        out,
    );
    for (m, c) in members.iter().zip(copies) {
        m.fast_put_back(c);
    }
    result
}

/// The rollout of [`ensemble_constraint_rollout`] on inference copies taken out of `members`.
#[allow(clippy::too_many_arguments)]
fn rollout_with(
    members: &[WorldModel],
    copies: &mut [FastWorldModel],
    obs: ArrayView2<'_, f32>,
    actions: ArrayView2<'_, f32>,
    policy: Option<&dyn Policy>,
    horizon: usize,
    gamma_risk: f32,
    out: &mut [f32],
) -> Result<()> {
    let rows = obs.nrows();
    let (od, ad) = (members[0].cfg.obs_dim, members[0].cfg.act_dim);
    for (m, c) in members.iter().zip(copies.iter_mut()) {
        c.rollout_begin(m, obs, actions)?;
    }
    let mut states = std::mem::take(&mut copies[0].stack_s);
    let mut acts = std::mem::take(&mut copies[0].stack_a);
    let k = members.len();
    states.resize(k * rows * od, 0.0);
    acts.resize(k * rows * ad, 0.0);
    out.fill(0.0);
    let mut weight = 1.0f32;
    let mut result = Ok(());
    for i in 0..horizon {
        let w = weight / k as f32;
        for (m, c) in members.iter().zip(copies.iter_mut()) {
            c.rollout_score(m, rows, w, out);
        }
        weight *= gamma_risk;
        if i + 1 == horizon {
            break;
        }
        for ((m, c), s) in members
            .iter()
            .zip(copies.iter_mut())
            .zip(states.chunks_exact_mut(rows * od))
        {
            c.rollout_advance(m, rows, s);
        }
        let policy = policy.expect("checked by the caller");
        let sv = ArrayView2::from_shape((k * rows, od), &states[..]).expect("stacked rows x obs");
        let av = ArrayViewMut2::from_shape((k * rows, ad), &mut acts[..]).expect("rows x act");
        if let Err(e) = policy.act_batch(sv, ActMode::Mean, &mut NoRng, av) {
            result = Err(ModelError::Data {
                what: "C_H rollout".into(),
                reason: format!("task policy failed: {e}"),
            });
            break;
        }
        for (c, a) in copies.iter_mut().zip(acts.chunks_exact(rows * ad)) {
            c.rollout_set_actions(a);
        }
    }
    copies[0].stack_s = states;
    copies[0].stack_a = acts;
    result
}
