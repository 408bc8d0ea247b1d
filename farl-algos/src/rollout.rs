//! The on-policy rollout: a fixed number of vectorised steps, stored time-major
//! (`t * n_envs + i`). Each row holds what the actor learns from on that step (an action, its
//! behaviour log-probability and whether the actor's surrogate counts the row at all, as
//! [`ShieldedSteps`] decides for the steps the shield took over), the critics' values at
//! collection time, rewards, costs, episode ends, the reached observations for bootstrapping and
//! the shield flags. [`Rollout`] fills the buffer: `act` samples the proposals and keeps their
//! log-probabilities and values (CleanRL's `get_action_and_value`), `observe` stores the executed
//! step with them, evaluating the policy again only where the executed action is what it learns
//! and the shield replaced the proposal.

use farl_core::io::state_file::StateFile;
use farl_core::{Error, Policy, Result, StepBatch};
use farl_models::nets::{GaussianPolicy, ValueNet};
use ndarray::{ArrayView2, ArrayViewMut2};
use rand::RngCore;
use serde::{Deserialize, Serialize};

/// What the actor learns on a step where the shield replaced its action (`shielded_steps`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ShieldedSteps {
    /// Leave the step out of the actor's surrogate (the default; docs/notes.md has the
    /// measurements). The critics still learn from it, and its outcome reaches the task
    /// policy's own steps through GAE. A recovery action is no sample of the task policy: it
    /// often sits far in its tail, where the surrogate's gradient is large and says nothing about
    /// the task.
    #[default]
    Skip,
    /// Learn the executed (recovery) action, scored by its log-probability under the task policy.
    Executed,
    /// Learn the action the task policy proposed, with what followed the recovery's action as its
    /// outcome (Recovery RL's task transitions: the shield is part of the environment). The
    /// proposal is a sample of the policy, so the surrogate stays on-policy, and a proposal the
    /// shield replaces is credited with the take-over's return, so the task policy itself learns
    /// to stop proposing it.
    Proposed,
}

impl ShieldedSteps {
    /// The actions of step `b` the actor's surrogate scores: the executed ones with
    /// [`ShieldedSteps::Executed`], the proposals otherwise (the same where the shield let the
    /// proposal through; on a skipped row the proposal keeps action and log-probability a pair).
    pub fn learned_actions<'a>(self, b: &StepBatch<'a>) -> ArrayView2<'a, f32> {
        match self {
            ShieldedSteps::Executed => b.actions,
            ShieldedSteps::Skip | ShieldedSteps::Proposed => b.proposed,
        }
    }

    /// The actor's weight of a row: 0 for a shielded row it skips, 1 otherwise.
    pub fn weight(self, shielded: bool) -> f32 {
        (!(shielded && self == ShieldedSteps::Skip)) as u8 as f32
    }
}

/// Preallocated storage for `steps` vectorised steps of `n_envs` envs.
#[derive(Clone, Debug)]
pub struct RolloutBuffer {
    n_envs: usize,
    steps: usize,
    obs_dim: usize,
    act_dim: usize,
    critics: usize,
    filled: usize,
    /// s_t, `(steps * n_envs, obs_dim)`.
    pub obs: Vec<f32>,
    /// a_t as the actor learns it ([`ShieldedSteps::learned_actions`]).
    pub actions: Vec<f32>,
    /// log π_old(a_t | s_t) of the stored action.
    pub log_probs: Vec<f32>,
    /// The actor's weight of the row ([`ShieldedSteps::weight`]).
    pub actor_weights: Vec<f32>,
    /// V(s_t) of each critic at collection time, critic-major (`c * capacity + k`).
    values: Vec<f32>,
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
    /// A buffer for `steps` vectorised steps and the values of `critics` critics.
    pub fn new(
        n_envs: usize,
        steps: usize,
        obs_dim: usize,
        act_dim: usize,
        critics: usize,
    ) -> Self {
        let n = n_envs * steps;
        Self {
            n_envs,
            steps,
            obs_dim,
            act_dim,
            critics,
            filled: 0,
            obs: vec![0.0; n * obs_dim],
            actions: vec![0.0; n * act_dim],
            log_probs: vec![0.0; n],
            actor_weights: vec![0.0; n],
            values: vec![0.0; n * critics],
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
    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.act_dim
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

    /// Critic `c`'s values of the stored steps.
    pub fn values(&self, c: usize) -> &[f32] {
        let cap = self.n_envs * self.steps;
        &self.values[c * cap..c * cap + self.len()]
    }

    /// Appends one vectorised step: the actions `mode` says the actor learns, their
    /// log-probabilities `log_probs` and each critic's `values` of the step.
    pub fn push(
        &mut self,
        b: &StepBatch<'_>,
        mode: ShieldedSteps,
        log_probs: &[f32],
        values: &[Vec<f32>],
    ) -> Result<()> {
        if self.is_full() {
            return Err(Error::DimMismatch {
                what: "rollout buffer steps (buffer is full; update before pushing)".into(),
                expected: self.steps,
                got: self.steps + 1,
            });
        }
        let n = self.n_envs;
        let actions = mode.learned_actions(b);
        self.check_step(b, actions, log_probs, values)?;
        let k0 = self.filled * n;
        let (od, ad) = (self.obs_dim, self.act_dim);
        copy_rows(b.obs, &mut self.obs[k0 * od..(k0 + n) * od]);
        copy_rows(b.next_obs, &mut self.next_obs[k0 * od..(k0 + n) * od]);
        copy_rows(actions, &mut self.actions[k0 * ad..(k0 + n) * ad]);
        self.log_probs[k0..k0 + n].copy_from_slice(log_probs);
        let cap = self.n_envs * self.steps;
        for (c, v) in values.iter().enumerate() {
            self.values[c * cap + k0..c * cap + k0 + n].copy_from_slice(v);
        }
        self.rewards[k0..k0 + n].copy_from_slice(b.rewards);
        self.costs[k0..k0 + n].copy_from_slice(b.costs);
        self.terminated[k0..k0 + n].copy_from_slice(b.terminated);
        for i in 0..n {
            // A step that is both is a termination (no bootstrap).
            self.truncated[k0 + i] = b.truncated[i] && !b.terminated[i];
            self.actor_weights[k0 + i] = mode.weight(b.shielded[i]);
        }
        self.shielded[k0..k0 + n].copy_from_slice(b.shielded);
        self.filled += 1;
        Ok(())
    }

    /// Refuses a step whose shapes do not fit the buffer.
    fn check_step(
        &self,
        b: &StepBatch<'_>,
        actions: ArrayView2<'_, f32>,
        log_probs: &[f32],
        values: &[Vec<f32>],
    ) -> Result<()> {
        let n = self.n_envs;
        let shape_ok = b.obs.dim() == (n, self.obs_dim)
            && b.next_obs.dim() == (n, self.obs_dim)
            && actions.dim() == (n, self.act_dim)
            && values.len() == self.critics
            && [
                b.rewards.len(),
                b.costs.len(),
                b.terminated.len(),
                b.truncated.len(),
                b.shielded.len(),
                log_probs.len(),
            ]
            .into_iter()
            .chain(values.iter().map(Vec::len))
            .all(|l| l == n);
        if !shape_ok {
            return Err(Error::DimMismatch {
                what: format!(
                    "rollout step batch (obs {:?}, actions {:?}, {} rewards, {} critics) for {} envs",
                    b.obs.dim(),
                    actions.dim(),
                    b.rewards.len(),
                    values.len(),
                    n
                ),
                expected: n,
                got: b.rewards.len(),
            });
        }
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
    /// Stored actions as an `(len, act_dim)` view.
    pub fn actions_view(&self) -> ArrayView2<'_, f32> {
        ArrayView2::from_shape(
            (self.len(), self.act_dim),
            &self.actions[..self.len() * self.act_dim],
        )
        .expect("consistent")
    }

    /// Fraction of stored steps the shield replaced.
    pub fn shielded_fraction(&self) -> f32 {
        let n = self.len();
        self.shielded[..n].iter().filter(|&&s| s).count() as f32 / n.max(1) as f32
    }
}

/// What [`Rollout::act`] computed with one step's proposals, kept for [`Rollout::observe`].
#[derive(Clone, Debug, Default)]
struct Proposals {
    obs: Vec<f32>,
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    values: Vec<Vec<f32>>,
    pending: bool,
}

impl Proposals {
    /// True when the record was made for step `b` (its observations and proposals).
    fn made_for(&self, b: &StepBatch<'_>) -> bool {
        let same = |flat: &[f32], v: ArrayView2<'_, f32>| {
            flat.len() == v.len()
                && flat
                    .iter()
                    .zip(v.iter())
                    .all(|(a, b)| a.to_bits() == b.to_bits())
        };
        self.pending && same(&self.obs, b.obs) && same(&self.actions, b.proposed)
    }
}

/// The most envs a saved rollout may hold.
const MAX_STATE_ENVS: usize = 1 << 16;

/// The rollout an on-policy learner collects with its actor and critics.
#[derive(Clone, Debug)]
pub struct Rollout {
    rollout_steps: usize,
    mode: ShieldedSteps,
    buf: Option<RolloutBuffer>,
    proposals: Proposals,
}

impl Rollout {
    /// A rollout of `rollout_steps` transitions summed over envs (rounded up to a multiple of the
    /// env count), learning shielded steps as `mode` says.
    pub fn new(rollout_steps: usize, mode: ShieldedSteps) -> Self {
        Self {
            rollout_steps,
            mode,
            buf: None,
            proposals: Proposals::default(),
        }
    }

    /// Samples `actor`'s proposals for `obs` into `out` with `rng` and keeps their
    /// log-probabilities and the `critics`' values of `obs` for the step's `observe`.
    pub fn act(
        &mut self,
        actor: &GaussianPolicy,
        critics: &[&ValueNet],
        obs: ArrayView2<'_, f32>,
        rng: &mut dyn RngCore,
        mut out: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        let p = &mut self.proposals;
        p.pending = false;
        p.log_probs = actor.sample_with_log_probs(obs, rng, out.view_mut())?;
        p.values = critics
            .iter()
            .map(|c| c.predict(obs))
            .collect::<std::result::Result<_, _>>()?;
        p.obs.clear();
        p.obs.extend(obs.iter());
        p.actions.clear();
        p.actions.extend(out.iter());
        p.pending = true;
        Ok(())
    }

    /// Stores executed step `b`. The log-probabilities and values come from this step's `act`
    /// where it was called for it; the policy is evaluated again only for
    /// [`ShieldedSteps::Executed`] on a step with a shielded row (for every row, so each stored
    /// value is what one evaluation of the whole step gives), or without a record.
    pub fn observe(
        &mut self,
        actor: &GaussianPolicy,
        critics: &[&ValueNet],
        b: &StepBatch<'_>,
    ) -> Result<()> {
        let p = &mut self.proposals;
        let recorded = p.made_for(b);
        p.pending = false;
        if !recorded {
            p.values = critics
                .iter()
                .map(|c| c.predict(b.obs))
                .collect::<std::result::Result<_, _>>()?;
        }
        let replaced = self.mode == ShieldedSteps::Executed && b.shielded.iter().any(|&s| s);
        if !recorded || replaced {
            p.log_probs = actor.log_probs(b.obs, self.mode.learned_actions(b))?;
        }
        let n = b.obs.nrows();
        let buf = match self.buf.take() {
            Some(buf) if buf.n_envs() == n => self.buf.insert(buf),
            _ => {
                let steps = self.rollout_steps.div_ceil(n.max(1)).max(1);
                let (od, ad) = (actor.obs_dim(), actor.act_dim());
                self.buf
                    .insert(RolloutBuffer::new(n, steps, od, ad, critics.len()))
            }
        };
        buf.push(b, self.mode, &p.log_probs, &p.values)
    }

    /// True when the rollout is full.
    pub fn is_full(&self) -> bool {
        self.buf.as_ref().is_some_and(|b| b.is_full())
    }

    /// The full rollout, or an error naming `component` before it is full.
    pub fn full(&self, component: &str) -> Result<&RolloutBuffer> {
        match &self.buf {
            Some(b) if b.is_full() => Ok(b),
            _ => Err(Error::Unsupported {
                component: component.into(),
                operation: "update before a full rollout".into(),
            }),
        }
    }

    /// Starts the next rollout (storage is kept).
    pub fn clear(&mut self) {
        if let Some(b) = self.buf.as_mut() {
            b.clear();
        }
    }

    /// Adds the steps collected so far to `state` (a resumable session; taken between steps,
    /// when no proposal is pending).
    pub fn write_state(&self, state: &mut StateFile) -> Result<()> {
        let Some(b) = &self.buf else {
            return state.put("rollout.envs", &0usize);
        };
        let n = b.len();
        let cap = b.n_envs * b.steps;
        state.put("rollout.envs", &b.n_envs)?;
        state.put("rollout.filled", &b.filled)?;
        state.put_array("rollout.obs", &b.obs[..n * b.obs_dim]);
        state.put_array("rollout.next_obs", &b.next_obs[..n * b.obs_dim]);
        state.put_array("rollout.actions", &b.actions[..n * b.act_dim]);
        state.put_array("rollout.log_probs", &b.log_probs[..n]);
        state.put_array("rollout.actor_weights", &b.actor_weights[..n]);
        for c in 0..b.critics {
            state.put_array(
                &format!("rollout.values{c}"),
                &b.values[c * cap..c * cap + n],
            );
        }
        state.put_array("rollout.rewards", &b.rewards[..n]);
        state.put_array("rollout.costs", &b.costs[..n]);
        state.put("rollout.terminated", &b.terminated[..n])?;
        state.put("rollout.truncated", &b.truncated[..n])?;
        state.put("rollout.shielded", &b.shielded[..n])
    }

    /// Restores what [`Rollout::write_state`] wrote, for an actor of `obs_dim`/`act_dim` and
    /// `critics` critics; refuses steps of other sizes.
    pub fn read_state(
        &mut self,
        state: &StateFile,
        (obs_dim, act_dim): (usize, usize),
        critics: usize,
    ) -> Result<()> {
        let envs: usize = state.get("rollout.envs")?;
        self.proposals = Proposals::default();
        if envs == 0 {
            self.buf = None;
            return Ok(());
        }
        // Bounds what a crafted file can make this allocate (a VecEnv of more is not run).
        if envs > MAX_STATE_ENVS {
            return Err(state.error(format!(
                "a rollout of {envs} envs (at most {MAX_STATE_ENVS})"
            )));
        }
        let steps = self.rollout_steps.div_ceil(envs).max(1);
        let filled: usize = state.get("rollout.filled")?;
        if filled > steps {
            return Err(state.error(format!("{filled} stored steps, the rollout holds {steps}")));
        }
        let mut b = RolloutBuffer::new(envs, steps, obs_dim, act_dim, critics);
        let n = filled * envs;
        let cap = envs * steps;
        let copy = |name: &str, into: &mut [f32]| -> Result<()> {
            into.copy_from_slice(state.array(name, into.len())?);
            Ok(())
        };
        copy("rollout.obs", &mut b.obs[..n * obs_dim])?;
        copy("rollout.next_obs", &mut b.next_obs[..n * obs_dim])?;
        copy("rollout.actions", &mut b.actions[..n * act_dim])?;
        copy("rollout.log_probs", &mut b.log_probs[..n])?;
        copy("rollout.actor_weights", &mut b.actor_weights[..n])?;
        for c in 0..critics {
            copy(
                &format!("rollout.values{c}"),
                &mut b.values[c * cap..c * cap + n],
            )?;
        }
        copy("rollout.rewards", &mut b.rewards[..n])?;
        copy("rollout.costs", &mut b.costs[..n])?;
        for (name, into) in [
            ("rollout.terminated", &mut b.terminated),
            ("rollout.truncated", &mut b.truncated),
            ("rollout.shielded", &mut b.shielded),
        ] {
            let flags: Vec<bool> = state.get(name)?;
            if flags.len() != n {
                return Err(state.error(format!(
                    "`{name}` holds {} flags, {n} expected",
                    flags.len()
                )));
            }
            into[..n].copy_from_slice(&flags);
        }
        b.filled = filled;
        self.buf = Some(b);
        Ok(())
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
    use farl_core::rng::rng_from_seed;
    use farl_models::nets::{GaussianPolicyConfig, ValueNetConfig};
    use ndarray::{array, Array2};

    #[test]
    fn push_stores_time_major_and_refuses_overflow_and_bad_shapes() {
        let mut buf = RolloutBuffer::new(2, 2, 1, 1, 1);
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
        let values = [vec![0.3, 0.4]];
        buf.push(&b, ShieldedSteps::Skip, &[-1.0, -2.0], &values)
            .unwrap();
        buf.push(&b, ShieldedSteps::Executed, &[-1.0, -2.0], &values)
            .unwrap();
        assert!(buf.is_full());
        assert_eq!(buf.len(), 4);
        assert_eq!(buf.obs_view()[(3, 0)], 1.0);
        assert_eq!(buf.rewards, vec![1.0, 2.0, 1.0, 2.0]);
        assert_eq!(buf.values(0), &[0.3, 0.4, 0.3, 0.4]);
        // Terminated wins over truncated.
        assert_eq!(buf.truncated, vec![true, false, true, false]);
        assert_eq!(buf.shielded_fraction(), 0.5);
        // Skipping leaves the shielded row out of the actor's surrogate; learning it does not.
        assert_eq!(buf.actor_weights, vec![0.0, 1.0, 1.0, 1.0]);
        assert!(buf
            .push(&b, ShieldedSteps::Skip, &[0.0, 0.0], &values)
            .is_err());
        buf.clear();
        let err = buf
            .push(&b, ShieldedSteps::Skip, &[0.0], &values)
            .unwrap_err()
            .to_string();
        assert!(err.contains("rollout step batch"), "{err}");
        assert!(buf.push(&b, ShieldedSteps::Skip, &[0.0; 2], &[]).is_err());
    }

    /// Acts on two envs, perturbs the actor, then observes the step with env 0 shielded, its
    /// proposal replaced by `executed`: which log-probabilities were stored tells whether the
    /// record of `act` was used (the actor before the perturbation) or the policy evaluated again.
    fn stored_after_act(
        mode: ShieldedSteps,
        observe_what_was_acted_on: bool,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut actor = GaussianPolicy::new(GaussianPolicyConfig::new(2, 1).hidden(&[8]), 1);
        let critic = ValueNet::new(ValueNetConfig::new(2).hidden(&[8]), 2).unwrap();
        let obs = array![[0.2f32, -0.1], [0.5, 0.4]];
        let mut proposed = Array2::zeros((2, 1));
        let mut r = Rollout::new(2, mode);
        r.act(
            &actor,
            &[&critic],
            obs.view(),
            &mut rng_from_seed(3),
            proposed.view_mut(),
        )
        .unwrap();
        let before = actor.log_probs(obs.view(), proposed.view()).unwrap();
        let id = actor.store().ids().next().unwrap();
        let shifted: Vec<f32> = actor.store().values(id).iter().map(|v| v + 0.3).collect();
        actor.store_mut().set_values(id, &shifted).unwrap();
        let mut executed = proposed.clone();
        executed[(0, 0)] = -2.0;
        let seen = if observe_what_was_acted_on {
            obs.clone()
        } else {
            obs.mapv(|v| v + 1.0)
        };
        r.observe(
            &actor,
            &[&critic],
            &StepBatch {
                obs: seen.view(),
                actions: executed.view(),
                proposed: proposed.view(),
                rewards: &[0.0, 0.0],
                costs: &[0.0, 0.0],
                terminated: &[false, false],
                truncated: &[false, false],
                next_obs: seen.view(),
                shielded: &[true, false],
            },
        )
        .unwrap();
        let stored = r.full("test").unwrap().log_probs.clone();
        let again = actor.log_probs(
            seen.view(),
            mode.learned_actions(&StepBatch {
                obs: seen.view(),
                actions: executed.view(),
                proposed: proposed.view(),
                rewards: &[],
                costs: &[],
                terminated: &[],
                truncated: &[],
                next_obs: seen.view(),
                shielded: &[],
            }),
        );
        (stored, before, again.unwrap())
    }

    #[test]
    fn observe_keeps_the_log_probs_of_act_and_evaluates_again_only_for_executed_take_overs() {
        for mode in [ShieldedSteps::Skip, ShieldedSteps::Proposed] {
            let (stored, before, again) = stored_after_act(mode, true);
            assert_eq!(stored, before, "{mode:?}");
            assert_ne!(stored, again, "{mode:?}: the perturbation must show");
        }
        // The executed action of a shielded row needs its own log-probability.
        let (stored, before, again) = stored_after_act(ShieldedSteps::Executed, true);
        assert_eq!(stored, again);
        assert_ne!(stored[0], before[0]);
        // A step that is not the one acted on is evaluated afresh.
        let (stored, _, again) = stored_after_act(ShieldedSteps::Skip, false);
        assert_eq!(stored, again);
    }

    #[test]
    fn shielded_steps_parse_by_name() {
        #[derive(Deserialize)]
        struct C {
            shielded_steps: ShieldedSteps,
        }
        for (s, e) in [
            ("skip", ShieldedSteps::Skip),
            ("executed", ShieldedSteps::Executed),
            ("proposed", ShieldedSteps::Proposed),
        ] {
            let c: C = toml::from_str(&format!("shielded_steps = \"{s}\"")).unwrap();
            assert_eq!(c.shielded_steps, e);
        }
        assert!(toml::from_str::<C>("shielded_steps = \"recovery\"").is_err());
        assert_eq!(ShieldedSteps::default(), ShieldedSteps::Skip);
    }
}
