//! The on-policy rollout buffer: a fixed number of vectorised steps, stored time-major
//! (`t * n_envs + i`), holding what the shield *executed*, the behaviour log-probabilities and
//! values PPO needs, the reached observations for bootstrapping, and the shield flags.

use farl_core::{Error, Result, StepBatch};
use ndarray::ArrayView2;

/// Preallocated storage for `steps` vectorised steps of `n_envs` envs.
#[derive(Clone, Debug)]
pub struct RolloutBuffer {
    n_envs: usize,
    steps: usize,
    obs_dim: usize,
    act_dim: usize,
    filled: usize,
    /// s_t, `(steps * n_envs, obs_dim)`.
    pub obs: Vec<f32>,
    /// Executed a_t (the task policy's proposal instead where the learner trains on proposals,
    /// `PpoConfig::actor_learns_proposed`).
    pub actions: Vec<f32>,
    /// log π_old(a_t | s_t) of the stored action.
    pub log_probs: Vec<f32>,
    /// V(s_t) at collection time.
    pub values: Vec<f32>,
    /// r_t (unscaled).
    pub rewards: Vec<f32>,
    /// c_t.
    pub costs: Vec<f32>,
    /// Episode ended by the task or a failure.
    pub terminated: Vec<bool>,
    /// Episode cut by the time limit.
    pub truncated: Vec<bool>,
    /// The shield replaced the task action.
    pub shielded: Vec<bool>,
    /// s_{t+1} as reached (before auto-reset).
    pub next_obs: Vec<f32>,
}

impl RolloutBuffer {
    /// A buffer for `steps` vectorised steps.
    pub fn new(n_envs: usize, steps: usize, obs_dim: usize, act_dim: usize) -> Self {
        let n = n_envs * steps;
        Self {
            n_envs,
            steps,
            obs_dim,
            act_dim,
            filled: 0,
            obs: vec![0.0; n * obs_dim],
            actions: vec![0.0; n * act_dim],
            log_probs: vec![0.0; n],
            values: vec![0.0; n],
            rewards: vec![0.0; n],
            costs: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            shielded: vec![false; n],
            next_obs: vec![0.0; n * obs_dim],
        }
    }

    /// Envs per step.
    pub fn n_envs(&self) -> usize {
        self.n_envs
    }
    /// Vectorised steps stored so far.
    pub fn filled_steps(&self) -> usize {
        self.filled
    }
    /// Transitions stored so far (`filled_steps * n_envs`).
    pub fn len(&self) -> usize {
        self.filled * self.n_envs
    }
    /// True before the first push.
    pub fn is_empty(&self) -> bool {
        self.filled == 0
    }
    /// True when every step slot is used.
    pub fn is_full(&self) -> bool {
        self.filled == self.steps
    }
    /// Forgets the stored steps (storage is kept).
    pub fn clear(&mut self) {
        self.filled = 0;
    }

    /// Appends one vectorised step with the learner's log-probs and values of it.
    pub fn push(&mut self, b: &StepBatch<'_>, log_probs: &[f32], values: &[f32]) -> Result<()> {
        if self.is_full() {
            return Err(Error::DimMismatch {
                what: "rollout buffer steps (buffer is full; update before pushing)".into(),
                expected: self.steps,
                got: self.steps + 1,
            });
        }
        let n = self.n_envs;
        let shape_ok = b.obs.dim() == (n, self.obs_dim)
            && b.next_obs.dim() == (n, self.obs_dim)
            && b.actions.dim() == (n, self.act_dim)
            && [
                b.rewards.len(),
                b.costs.len(),
                b.terminated.len(),
                b.truncated.len(),
                b.shielded.len(),
                log_probs.len(),
                values.len(),
            ]
            .iter()
            .all(|&l| l == n);
        if !shape_ok {
            return Err(Error::DimMismatch {
                what: format!(
                    "rollout step batch (obs {:?}, actions {:?}, {} rewards) for {} envs",
                    b.obs.dim(),
                    b.actions.dim(),
                    b.rewards.len(),
                    n
                ),
                expected: n,
                got: b.rewards.len(),
            });
        }
        let k0 = self.filled * n;
        copy_rows(
            b.obs,
            &mut self.obs[k0 * self.obs_dim..(k0 + n) * self.obs_dim],
        );
        copy_rows(
            b.next_obs,
            &mut self.next_obs[k0 * self.obs_dim..(k0 + n) * self.obs_dim],
        );
        copy_rows(
            b.actions,
            &mut self.actions[k0 * self.act_dim..(k0 + n) * self.act_dim],
        );
        self.log_probs[k0..k0 + n].copy_from_slice(log_probs);
        self.values[k0..k0 + n].copy_from_slice(values);
        self.rewards[k0..k0 + n].copy_from_slice(b.rewards);
        self.costs[k0..k0 + n].copy_from_slice(b.costs);
        self.terminated[k0..k0 + n].copy_from_slice(b.terminated);
        for i in 0..n {
            // A step that is both is a termination (no bootstrap).
            self.truncated[k0 + i] = b.truncated[i] && !b.terminated[i];
        }
        self.shielded[k0..k0 + n].copy_from_slice(b.shielded);
        self.filled += 1;
        Ok(())
    }

    /// Stored observations as an `(len, obs_dim)` view.
    pub fn obs_view(&self) -> ArrayView2<'_, f32> {
        ArrayView2::from_shape(
            (self.len(), self.obs_dim),
            &self.obs[..self.len() * self.obs_dim],
        )
        .expect("consistent")
    }
    /// Stored reached observations as an `(len, obs_dim)` view.
    pub fn next_obs_view(&self) -> ArrayView2<'_, f32> {
        ArrayView2::from_shape(
            (self.len(), self.obs_dim),
            &self.next_obs[..self.len() * self.obs_dim],
        )
        .expect("consistent")
    }
    /// Stored executed actions as an `(len, act_dim)` view.
    pub fn actions_view(&self) -> ArrayView2<'_, f32> {
        ArrayView2::from_shape(
            (self.len(), self.act_dim),
            &self.actions[..self.len() * self.act_dim],
        )
        .expect("consistent")
    }
    /// The truncation flags with each task-policy step after which the shield takes over marked
    /// truncated too (unless it terminated), so a critic of the task policy's own value
    /// bootstraps there from V(s_{t+1}) instead of following the recovery's returns. The last
    /// stored step's successor is unknown and is left as it is.
    pub fn truncated_at_takeovers(&self) -> Vec<bool> {
        let (n, e) = (self.len(), self.n_envs);
        (0..n)
            .map(|k| {
                let hands_over = !self.shielded[k] && k + e < n && self.shielded[k + e];
                self.truncated[k] || (hands_over && !self.terminated[k])
            })
            .collect()
    }

    /// Fraction of stored steps the shield replaced.
    pub fn shielded_fraction(&self) -> f32 {
        let n = self.len();
        self.shielded[..n].iter().filter(|&&s| s).count() as f32 / n.max(1) as f32
    }
}

/// Copies a (possibly non-contiguous) 2-D view into a flat row-major slice.
pub(crate) fn copy_rows(src: ArrayView2<'_, f32>, dst: &mut [f32]) {
    match src.as_slice() {
        Some(s) => dst.copy_from_slice(s),
        None => {
            let cols = src.ncols();
            for (r, row) in src.rows().into_iter().enumerate() {
                for (c, v) in row.iter().enumerate() {
                    dst[r * cols + c] = *v;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    #[test]
    fn push_stores_time_major_and_refuses_overflow_and_bad_shapes() {
        let mut buf = RolloutBuffer::new(2, 2, 1, 1);
        let obs = array![[0.0f32], [1.0]];
        let next = array![[0.5f32], [1.5]];
        let act = array![[0.1f32], [0.2]];
        let b = StepBatch {
            obs: obs.view(),
            actions: act.view(),
            proposed: act.view(),
            rewards: &[1.0, 2.0],
            costs: &[0.0, 1.0],
            terminated: &[false, true],
            truncated: &[true, true],
            next_obs: next.view(),
            shielded: &[true, false],
        };
        buf.push(&b, &[-1.0, -2.0], &[0.3, 0.4]).unwrap();
        buf.push(&b, &[-1.0, -2.0], &[0.3, 0.4]).unwrap();
        assert!(buf.is_full());
        assert_eq!(buf.len(), 4);
        assert_eq!(buf.obs_view()[(3, 0)], 1.0);
        assert_eq!(buf.rewards, vec![1.0, 2.0, 1.0, 2.0]);
        // Terminated wins over truncated.
        assert_eq!(buf.truncated, vec![true, false, true, false]);
        assert_eq!(buf.shielded_fraction(), 0.5);
        assert!(buf.push(&b, &[0.0, 0.0], &[0.0, 0.0]).is_err());
        buf.clear();
        let err = buf.push(&b, &[0.0], &[0.0, 0.0]).unwrap_err().to_string();
        assert!(err.contains("rollout step batch"), "{err}");
    }

    #[test]
    fn a_task_step_before_a_take_over_is_cut_but_a_terminating_one_stays_terminal() {
        // One env, five steps: task, task, shielded, shielded, task; then the same with the
        // second step terminating.
        let run = |terminated_at_1: bool| {
            let mut buf = RolloutBuffer::new(1, 5, 1, 1);
            let (o, a) = (array![[0.0f32]], array![[0.0f32]]);
            for t in 0..5 {
                buf.push(
                    &StepBatch {
                        obs: o.view(),
                        actions: a.view(),
                        proposed: a.view(),
                        rewards: &[0.0],
                        costs: &[0.0],
                        terminated: &[terminated_at_1 && t == 1],
                        truncated: &[false],
                        next_obs: o.view(),
                        shielded: &[t == 2 || t == 3],
                    },
                    &[0.0],
                    &[0.0],
                )
                .unwrap();
            }
            buf.truncated_at_takeovers()
        };
        assert_eq!(run(false), vec![false, true, false, false, false]);
        assert_eq!(run(true), vec![false; 5]);
    }
}
