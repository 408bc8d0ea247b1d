//! H-step training sequences from a [`Dataset`], with failure oversampling.

use farl_core::Dataset;
use rand::Rng;

use crate::error::{ModelError, Result};

/// A batch of `batch` sequences of `horizon` consecutive transitions of one episode, stored
/// time-major: row `t * batch + b` is step `t` of sequence `b`.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceBatch {
    /// Sequences.
    pub batch: usize,
    /// Steps per sequence (H).
    pub horizon: usize,
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// s_0 … s_H, `(H + 1) · batch · obs_dim` (raw, unnormalised).
    pub obs: Vec<f32>,
    /// a_0 … a_{H−1}, `H · batch · act_dim`.
    pub actions: Vec<f32>,
    /// r_0 … r_{H−1}, `H · batch`.
    pub rewards: Vec<f32>,
    /// c_0 … c_{H−1} ∈ {0, 1}, `H · batch`.
    pub costs: Vec<f32>,
    /// Whether step t ended its episode by termination, `H · batch`.
    pub terminated: Vec<bool>,
    /// 1 for real steps, 0 for padding past the end of the episode, `H · batch`.
    pub mask: Vec<f32>,
}

impl SequenceBatch {
    /// Checks that every buffer has the length its sizes imply (the fields are public, so a
    /// hand-built batch may not).
    pub fn validate(&self) -> Result<()> {
        let (b, h) = (self.batch, self.horizon);
        for (what, expected, got) in [
            ("sequence obs", (h + 1) * b * self.obs_dim, self.obs.len()),
            ("sequence actions", h * b * self.act_dim, self.actions.len()),
            ("sequence rewards", h * b, self.rewards.len()),
            ("sequence costs", h * b, self.costs.len()),
            ("sequence terminated", h * b, self.terminated.len()),
            ("sequence mask", h * b, self.mask.len()),
        ] {
            crate::error::check_dim(what, expected, got)?;
        }
        for (what, v) in [
            ("sequence rewards", &self.rewards),
            ("sequence costs", &self.costs),
        ] {
            crate::error::check_finite(what, v)?;
        }
        Ok(())
    }

    /// Sequences `range` of the batch (every step of each), e.g. one half for a second core.
    pub fn sequences(&self, range: std::ops::Range<usize>) -> SequenceBatch {
        let (b, h) = (self.batch, self.horizon);
        let per_step =
            |v: &[f32], width: usize, steps: usize| step_rows(v, b, width, steps, range.clone());
        SequenceBatch {
            batch: range.len(),
            horizon: h,
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            obs: per_step(&self.obs, self.obs_dim, h + 1),
            actions: per_step(&self.actions, self.act_dim, h),
            rewards: per_step(&self.rewards, 1, h),
            costs: per_step(&self.costs, 1, h),
            terminated: step_rows(&self.terminated, b, 1, h, range.clone()),
            mask: per_step(&self.mask, 1, h),
        }
    }

    /// Observations at step `t` (`batch · obs_dim`).
    pub fn obs_at(&self, t: usize) -> &[f32] {
        let n = self.batch * self.obs_dim;
        &self.obs[t * n..(t + 1) * n]
    }
    /// Actions at step `t`.
    pub fn actions_at(&self, t: usize) -> &[f32] {
        let n = self.batch * self.act_dim;
        &self.actions[t * n..(t + 1) * n]
    }
    /// Rewards at step `t`.
    pub fn rewards_at(&self, t: usize) -> &[f32] {
        &self.rewards[t * self.batch..(t + 1) * self.batch]
    }
    /// Costs at step `t`.
    pub fn costs_at(&self, t: usize) -> &[f32] {
        &self.costs[t * self.batch..(t + 1) * self.batch]
    }
    /// Termination flags at step `t`.
    pub fn terminated_at(&self, t: usize) -> &[bool] {
        &self.terminated[t * self.batch..(t + 1) * self.batch]
    }
    /// Validity mask at step `t`.
    pub fn mask_at(&self, t: usize) -> &[f32] {
        &self.mask[t * self.batch..(t + 1) * self.batch]
    }
    /// Fraction of real steps with cost 1.
    pub fn cost_fraction(&self) -> f32 {
        let valid = self.mask.iter().sum::<f32>().max(1.0);
        self.costs.iter().filter(|&&c| c > 0.5).count() as f32 / valid
    }
}

/// Rows `range` of each of `steps` time-major steps of `batch` rows of `width` values.
pub(crate) fn step_rows<T: Copy>(
    v: &[T],
    batch: usize,
    width: usize,
    steps: usize,
    range: std::ops::Range<usize>,
) -> Vec<T> {
    (0..steps)
        .flat_map(|t| &v[(t * batch + range.start) * width..(t * batch + range.end) * width])
        .copied()
        .collect()
}

/// Draws [`SequenceBatch`]es from a dataset. A sequence may start at any transition and never
/// crosses an episode boundary: steps past the episode's end are padding with mask 0. (A failure
/// ends its episode, so without padding it could only ever sit at the last step of a window and
/// the constraint head would never see it on an encoded state.) With probability
/// `failure_fraction` a sequence is drawn among those containing a cost-1 step.
pub struct SequenceSampler<'d> {
    data: &'d Dataset,
    horizon: usize,
    failure_fraction: f32,
    starts: Vec<(usize, usize)>,
    failure_starts: Vec<(usize, usize)>,
    rng: farl_core::rng::FarlRng,
}

impl<'d> SequenceSampler<'d> {
    /// Indexes the valid sequence starts of `data`.
    pub fn new(
        data: &'d Dataset,
        horizon: usize,
        failure_fraction: f32,
        seed: u64,
    ) -> Result<Self> {
        if horizon == 0 {
            return Err(ModelError::Config("horizon must be ≥ 1".into()));
        }
        let costs = data.costs();
        let mut starts = Vec::new();
        let mut failure_starts = Vec::new();
        for ep in data.episodes() {
            for s in ep.range.clone() {
                let end = ep.range.end;
                starts.push((s, end));
                if (s..(s + horizon).min(end)).any(|i| costs[i] > 0.5) {
                    failure_starts.push((s, end));
                }
            }
        }
        if starts.is_empty() {
            return Err(ModelError::Data {
                what: "world-model sequences".into(),
                reason: "the dataset is empty".into(),
            });
        }
        Ok(Self {
            data,
            horizon,
            failure_fraction: failure_fraction.clamp(0.0, 1.0),
            starts,
            failure_starts,
            rng: farl_core::rng::rng_from_seed(seed),
        })
    }

    /// Number of valid sequence starts.
    pub fn num_sequences(&self) -> usize {
        self.starts.len()
    }

    /// Number of starts whose sequence contains a failure.
    pub fn num_failure_sequences(&self) -> usize {
        self.failure_starts.len()
    }

    /// Draws a batch.
    pub fn sample(&mut self, batch: usize) -> SequenceBatch {
        let (h, od, ad) = (self.horizon, self.data.obs_dim(), self.data.act_dim());
        let picks: Vec<(usize, usize)> = (0..batch)
            .map(|_| {
                let fail = !self.failure_starts.is_empty()
                    && self.rng.gen::<f32>() < self.failure_fraction;
                let pool = if fail {
                    &self.failure_starts
                } else {
                    &self.starts
                };
                pool[self.rng.gen_range(0..pool.len())]
            })
            .collect();
        let obs_all = self.data.obs();
        let next_all = self.data.next_obs();
        let act_all = self.data.actions();
        let rew = self.data.rewards();
        let cost = self.data.costs();
        let term = self.data.terminated();
        let mut out = SequenceBatch {
            batch,
            horizon: h,
            obs_dim: od,
            act_dim: ad,
            obs: Vec::with_capacity((h + 1) * batch * od),
            actions: Vec::with_capacity(h * batch * ad),
            rewards: Vec::with_capacity(h * batch),
            costs: Vec::with_capacity(h * batch),
            terminated: Vec::with_capacity(h * batch),
            mask: Vec::with_capacity(h * batch),
        };
        for t in 0..=h {
            for &(s, end) in &picks {
                let len = h.min(end - s);
                if t < len {
                    out.obs.extend(obs_all.row(s + t).iter());
                } else {
                    out.obs.extend(next_all.row(s + len - 1).iter());
                }
            }
        }
        for t in 0..h {
            for &(s, end) in &picks {
                if s + t < end {
                    out.actions.extend(act_all.row(s + t).iter());
                    out.rewards.push(rew[s + t]);
                    out.costs.push(cost[s + t]);
                    out.terminated.push(term[s + t]);
                    out.mask.push(1.0);
                } else {
                    out.actions.extend(std::iter::repeat_n(0.0, ad));
                    out.rewards.push(0.0);
                    out.costs.push(0.0);
                    out.terminated.push(false);
                    out.mask.push(0.0);
                }
            }
        }
        out
    }
}
