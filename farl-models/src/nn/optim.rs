//! Adam/AdamW with bias correction and global gradient-norm clipping over a [`ParamStore`], and
//! Polyak (soft) target updates.

use serde::{Deserialize, Serialize};

use farl_core::io::state_file::StateFile;

use super::params::{ParamId, ParamStore};
use super::Grads;

/// Adam hyperparameters. `weight_decay > 0` gives AdamW (decoupled decay).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f32,
    /// First-moment decay.
    pub beta1: f32,
    /// Second-moment decay.
    pub beta2: f32,
    /// Denominator ε.
    pub eps: f32,
    /// Decoupled weight decay (AdamW); 0 for Adam.
    pub weight_decay: f32,
    /// Clip the global gradient L2 norm to this value (`None`: no clipping).
    pub max_grad_norm: Option<f32>,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr: 3e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
            max_grad_norm: None,
        }
    }
}

impl AdamConfig {
    /// Sets the learning rate.
    pub fn lr(mut self, lr: f32) -> Self {
        self.lr = lr;
        self
    }
    /// Sets global grad-norm clipping.
    pub fn clip(mut self, max_norm: f32) -> Self {
        self.max_grad_norm = Some(max_norm);
        self
    }
    /// Sets decoupled weight decay (AdamW).
    pub fn weight_decay(mut self, wd: f32) -> Self {
        self.weight_decay = wd;
        self
    }
}

/// What one optimiser step saw.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepStats {
    /// Global gradient L2 norm before clipping.
    pub grad_norm: f32,
    /// Factor the gradients were scaled by (1 when not clipped).
    pub clip_scale: f32,
}

/// Adam state for the parameters of one store (or a subset of it).
#[derive(Clone, Debug)]
pub struct Adam {
    /// Hyperparameters; `lr` may be changed between steps (schedules).
    pub cfg: AdamConfig,
    t: u64,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    scratch: Vec<f32>,
}

impl Adam {
    /// Fresh optimiser state.
    pub fn new(cfg: AdamConfig) -> Self {
        Self {
            cfg,
            t: 0,
            m: Vec::new(),
            v: Vec::new(),
            scratch: Vec::new(),
        }
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.t
    }

    /// Adds the step count and the moments to `state` under `prefix` (a resumable session).
    pub fn write_state(&self, state: &mut StateFile, prefix: &str) -> farl_core::Result<()> {
        state.put(&format!("{prefix}.t"), &self.t)?;
        state.put(&format!("{prefix}.slots"), &self.m.len())?;
        for (i, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            state.put_array(&format!("{prefix}.m{i}"), m);
            state.put_array(&format!("{prefix}.v{i}"), v);
        }
        Ok(())
    }

    /// Restores what [`Adam::write_state`] wrote, for an optimiser that steps every parameter
    /// of `store` ([`Adam::step`]); refuses moments of another parameter set.
    pub fn read_state(
        &mut self,
        state: &StateFile,
        prefix: &str,
        store: &ParamStore,
    ) -> farl_core::Result<()> {
        let t: u64 = state.get(&format!("{prefix}.t"))?;
        let slots: usize = state.get(&format!("{prefix}.slots"))?;
        // Before its first step an optimiser has no moments; after it, one per parameter.
        if slots != 0 && slots != store.len() {
            return Err(state.error(format!(
                "`{prefix}` holds moments of {slots} parameters, the network has {}",
                store.len()
            )));
        }
        let mut m = Vec::with_capacity(slots);
        let mut v = Vec::with_capacity(slots);
        for (i, id) in store.ids().take(slots).enumerate() {
            let n = numel(store, id);
            m.push(state.array(&format!("{prefix}.m{i}"), n)?.to_vec());
            v.push(state.array(&format!("{prefix}.v{i}"), n)?.to_vec());
        }
        (self.t, self.m, self.v) = (t, m, v);
        Ok(())
    }

    /// Updates every parameter of `store` from `grads`.
    pub fn step(&mut self, store: &mut ParamStore, grads: &mut Grads) -> StepStats {
        let ids: Vec<ParamId> = store.ids().collect();
        self.step_params(store, grads, &ids)
    }

    /// Updates only `ids` (e.g. one component of a larger model). Use the same `ids` on every call
    /// with one `Adam`: its moment buffers are indexed by position in `ids`.
    pub fn step_params(
        &mut self,
        store: &mut ParamStore,
        grads: &mut Grads,
        ids: &[ParamId],
    ) -> StepStats {
        if self.m.len() != ids.len() {
            self.m = ids.iter().map(|&id| vec![0.0; numel(store, id)]).collect();
            self.v = self.m.clone();
        }
        let mut sq = 0.0f64;
        for &id in ids {
            let g = store.grad(grads, id);
            sq += g.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>();
        }
        let grad_norm = sq.sqrt() as f32;
        let clip_scale = match self.cfg.max_grad_norm {
            Some(max) if grad_norm > max => max / (grad_norm + 1e-6),
            _ => 1.0,
        };
        self.t += 1;
        let c = &self.cfg;
        let bc1 = 1.0 - c.beta1.powi(self.t as i32);
        let bc2 = 1.0 - c.beta2.powi(self.t as i32);
        let k = Kernel {
            lr: c.lr,
            b1: c.beta1,
            b2: c.beta2,
            eps: c.eps,
            wd: c.weight_decay,
            step: c.lr / bc1,
            inv_sqrt_bc2: 1.0 / bc2.sqrt(),
            scale: clip_scale,
        };
        for (slot, &id) in ids.iter().enumerate() {
            let n = numel(store, id);
            assert_eq!(
                self.m[slot].len(),
                n,
                "Adam used with a different parameter set"
            );
            self.scratch.resize(n, 0.0);
            store.get(id).copy_into(&mut self.scratch);
            let g = store.grad(grads, id);
            k.run(&mut self.scratch, g, &mut self.m[slot], &mut self.v[slot]);
            store.tensor_mut(id).copy_from(&self.scratch);
        }
        store.bump();
        StepStats {
            grad_norm,
            clip_scale,
        }
    }
}

fn numel(store: &ParamStore, id: ParamId) -> usize {
    let (r, c) = store.shape(id);
    r * c
}

#[derive(Clone, Copy)]
struct Kernel {
    lr: f32,
    b1: f32,
    b2: f32,
    eps: f32,
    wd: f32,
    step: f32,
    inv_sqrt_bc2: f32,
    scale: f32,
}

impl Kernel {
    #[inline(always)]
    fn body(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        let decay = 1.0 - self.lr * self.wd;
        for i in 0..p.len() {
            let gi = g[i] * self.scale;
            m[i] = self.b1 * m[i] + (1.0 - self.b1) * gi;
            v[i] = self.b2 * v[i] + (1.0 - self.b2) * gi * gi;
            let denom = v[i].sqrt() * self.inv_sqrt_bc2 + self.eps;
            p[i] = p[i] * decay - self.step * m[i] / denom;
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn body_avx2(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        self.body(p, g, m, v)
    }

    fn run(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        assert!(g.len() == p.len() && m.len() == p.len() && v.len() == p.len());
        #[cfg(target_arch = "x86_64")]
        if super::activation::has_avx2() {
            // SAFETY: features detected at run time.
            unsafe { self.body_avx2(p, g, m, v) };
            return;
        }
        self.body(p, g, m, v)
    }
}

/// Polyak update `target ← (1 − τ)·target + τ·online`, pairing `target_ids[i]` with `online_ids[i]`.
pub fn polyak_update(
    target: &mut ParamStore,
    target_ids: &[ParamId],
    online: &ParamStore,
    online_ids: &[ParamId],
    tau: f32,
) {
    assert_eq!(
        target_ids.len(),
        online_ids.len(),
        "Polyak: parameter lists differ"
    );
    for (&t, &o) in target_ids.iter().zip(online_ids) {
        assert_eq!(
            target.shape(t),
            online.shape(o),
            "Polyak: `{}` shape",
            target.name(t)
        );
        let mut tv = target.values(t);
        let ov = online.values(o);
        tv.iter_mut()
            .zip(&ov)
            .for_each(|(a, b)| *a = (1.0 - tau) * *a + tau * b);
        target.tensor_mut(t).copy_from(&tv);
    }
    target.bump();
}
