//! Environments: the [`Env`] trait, its spec and step result, snapshots, and [`VecEnv`].

use std::any::Any;
use std::sync::Arc;

use ndarray::{Array2, ArrayView2};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::failure::FailureKind;
use crate::rng::derive_seed;

/// Static description of an env: sizes, action bounds, episode length and control rate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Registry name of the task, e.g. `bounded-push`.
    pub name: String,
    /// Length of the flat observation vector.
    pub obs_dim: usize,
    /// Length of the flat action vector.
    pub act_dim: usize,
    /// Per-dimension lower action bound (actions are clipped to it by the env).
    pub action_low: Vec<f32>,
    /// Per-dimension upper action bound.
    pub action_high: Vec<f32>,
    /// Steps after which an episode is truncated.
    pub max_episode_steps: usize,
    /// Control steps per second.
    pub control_hz: f32,
}

impl EnvSpec {
    /// Refuses an action that must never reach the simulator or robot: wrong length or non-finite.
    /// Out-of-bound values are allowed (envs clip them, as MetaWorld does).
    pub fn check_action(&self, action: &[f32]) -> Result<()> {
        if action.len() != self.act_dim {
            return Err(Error::InvalidAction {
                env: self.name.clone(),
                reason: format!(
                    "expected {} action values, got {}",
                    self.act_dim,
                    action.len()
                ),
            });
        }
        if let Some(i) = action.iter().position(|v| !v.is_finite()) {
            return Err(Error::InvalidAction {
                env: self.name.clone(),
                reason: format!("action[{i}] is {} (not finite)", action[i]),
            });
        }
        Ok(())
    }

    /// Checks an observation buffer's length.
    pub fn check_obs_buffer(&self, obs: &[f32]) -> Result<()> {
        if obs.len() != self.obs_dim {
            return Err(Error::DimMismatch {
                what: format!("{} observation buffer", self.name),
                expected: self.obs_dim,
                got: obs.len(),
            });
        }
        Ok(())
    }
}

/// What one control step produced. Reward and cost side by side, as in Safety-Gymnasium.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepResult {
    /// Shaped task reward.
    pub reward: f32,
    /// Constraint indicator C(s, a) ∈ {0, 1}: 1 means this step was a failure.
    pub cost: f32,
    /// Which rule the failure broke, when the env names it (default `None`; read it through
    /// [`StepResult::failure`], which gives [`FailureKind::CONSTRAINT`] for a failure whose env
    /// names none). Ignored where `cost` is 0.
    #[serde(default)]
    pub failure_kind: Option<FailureKind>,
    /// The episode ended by the task (success-terminal tasks, or a failure when failures end episodes).
    pub terminated: bool,
    /// The episode was cut by the time limit.
    pub truncated: bool,
    /// The task's success condition holds in the new state.
    pub success: bool,
}

impl StepResult {
    /// Whether this step violated the constraint.
    pub fn is_failure(&self) -> bool {
        self.cost > 0.0
    }

    /// The kind of this step's failure: `None` exactly when [`is_failure`](Self::is_failure) is
    /// false; the env's [`failure_kind`](Self::failure_kind), or [`FailureKind::CONSTRAINT`]
    /// where it names none.
    pub fn failure(&self) -> Option<FailureKind> {
        self.is_failure()
            .then(|| self.failure_kind.unwrap_or(FailureKind::CONSTRAINT))
    }

    /// Whether the episode is over for any reason.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// Opaque full-simulator state captured by [`Env::snapshot`]. Cheap to clone (shared).
///
/// It carries the name of the env that made it so that restoring it into another env is a clear
/// error rather than undefined behaviour.
#[derive(Clone)]
pub struct EnvSnapshot {
    env: String,
    state: Arc<dyn Any + Send + Sync>,
}

impl EnvSnapshot {
    /// Wraps an env's state.
    pub fn new<T: Any + Send + Sync>(env: impl Into<String>, state: T) -> Self {
        Self {
            env: env.into(),
            state: Arc::new(state),
        }
    }

    /// Name of the env that produced it.
    pub fn env_name(&self) -> &str {
        &self.env
    }

    /// Recovers the env's own state type; an error if the snapshot came from another env type.
    pub fn state<T: Any>(&self, restoring_env: &str) -> Result<&T> {
        self.state
            .downcast_ref::<T>()
            .ok_or_else(|| Error::SnapshotMismatch {
                snapshot: self.env.clone(),
                env: restoring_env.to_string(),
            })
    }
}

impl std::fmt::Debug for EnvSnapshot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EnvSnapshot")
            .field("env", &self.env)
            .finish()
    }
}

/// A control task with rewards and constraint costs. Hot-path methods write into caller buffers
/// and must not allocate.
pub trait Env: Send {
    /// Sizes, bounds and rates.
    fn spec(&self) -> &EnvSpec;

    /// Starts a new episode whose randomisation is fully determined by `seed`; writes the first
    /// observation.
    fn reset(&mut self, seed: u64, obs_out: &mut [f32]) -> Result<()>;

    /// Applies `action` for one control step and writes the next observation. A NaN or
    /// wrong-length action is an [`Error::InvalidAction`], never a silent corruption.
    fn step(&mut self, action: &[f32], obs_out: &mut [f32]) -> Result<StepResult>;

    /// Captures the whole simulator state (used to start recovery demos from near-failure states
    /// and to test critics against ground truth).
    fn snapshot(&self) -> Result<EnvSnapshot>;

    /// Restores a state captured by [`Env::snapshot`] of the same env; writes its observation.
    fn restore(&mut self, snapshot: &EnvSnapshot, obs_out: &mut [f32]) -> Result<()>;

    /// How many copies of this env can run side by side: `None` (the default) any number, a
    /// physical robot `Some(1)`.
    fn max_parallel(&self) -> Option<usize> {
        None
    }
}

/// One finished episode, reported by [`VecEnv::step`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Which env of the vector.
    pub env_index: usize,
    /// Sum of rewards.
    pub ret: f32,
    /// Sum of costs (number of constraint-violating steps).
    pub cost: f32,
    /// Number of steps.
    pub length: usize,
    /// The success condition held at the last step.
    pub success: bool,
    /// At least one step had cost 1: a "failure episode" in the paper's metric.
    pub failure: bool,
    /// The kind of the episode's first failure ([`StepResult::failure`]); `None` when it had
    /// none.
    #[serde(default)]
    pub failure_kind: Option<FailureKind>,
}

/// N envs stepped together with batched buffers and automatic reset.
///
/// When an env's episode ends, its final observation is kept in [`VecEnv::final_obs`] (needed to
/// bootstrap values at truncation), the env is reset with the next seed of its stream, and the
/// reset observation is placed in [`VecEnv::obs`].
pub struct VecEnv {
    envs: Vec<Box<dyn Env>>,
    spec: EnvSpec,
    seed: u64,
    episodes_started: Vec<u64>,
    obs: Array2<f32>,
    final_obs: Array2<f32>,
    rewards: Vec<f32>,
    costs: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    success: Vec<bool>,
    ep_return: Vec<f32>,
    ep_cost: Vec<f32>,
    ep_len: Vec<usize>,
    ep_failure: Vec<Option<FailureKind>>,
    finished: Vec<EpisodeSummary>,
    results: Vec<Result<StepResult>>,
    step_threads: usize,
}

impl VecEnv {
    /// Wraps envs of one spec; episode seeds are derived from `seed`, env index and episode count.
    pub fn new(envs: Vec<Box<dyn Env>>, seed: u64) -> Result<Self> {
        let first = envs.first().ok_or_else(|| Error::DimMismatch {
            what: "VecEnv env list".into(),
            expected: 1,
            got: 0,
        })?;
        let spec = first.spec().clone();
        for e in &envs {
            if e.spec().obs_dim != spec.obs_dim || e.spec().act_dim != spec.act_dim {
                return Err(Error::DimMismatch {
                    what: format!("VecEnv member `{}` dims", e.spec().name),
                    expected: spec.obs_dim,
                    got: e.spec().obs_dim,
                });
            }
        }
        let n = envs.len();
        Ok(Self {
            envs,
            seed,
            episodes_started: vec![0; n],
            obs: Array2::zeros((n, spec.obs_dim)),
            final_obs: Array2::zeros((n, spec.obs_dim)),
            rewards: vec![0.0; n],
            costs: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            success: vec![false; n],
            ep_return: vec![0.0; n],
            ep_cost: vec![0.0; n],
            ep_len: vec![0; n],
            ep_failure: vec![None; n],
            finished: Vec::with_capacity(n),
            results: Vec::with_capacity(n),
            step_threads: 1,
            spec,
        })
    }

    /// Steps the envs on up to `threads` threads (each taking a contiguous block of envs); resets
    /// and bookkeeping stay on the caller's thread. Envs are independent, so the results are the
    /// same for every thread count; worth it when a step costs tens of microseconds (rapier
    /// scenes), not for toy envs, where spawning costs more than the step.
    pub fn with_step_threads(mut self, threads: usize) -> Self {
        self.step_threads = threads.clamp(1, self.envs.len());
        self
    }

    /// How many threads [`VecEnv::step`] uses.
    pub fn step_threads(&self) -> usize {
        self.step_threads
    }

    /// Number of envs.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Episodes each env has started so far (its running one included): with
    /// [`VecEnv::resume_episode_counts`], what a saved session needs to start the same episodes
    /// again.
    pub fn episode_counts(&self) -> &[u64] {
        &self.episodes_started
    }

    /// Makes the next [`VecEnv::reset_all`] start episode `counts[i]` of env `i`'s seed stream
    /// (the episode a saved session had just started), so a resumed run meets the same episodes.
    pub fn resume_episode_counts(&mut self, counts: &[u64]) -> Result<()> {
        if counts.len() != self.envs.len() {
            return Err(Error::DimMismatch {
                what: "VecEnv episode counts of a saved session".into(),
                expected: self.envs.len(),
                got: counts.len(),
            });
        }
        self.episodes_started.copy_from_slice(counts);
        Ok(())
    }

    /// Always false: a VecEnv holds at least one env.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The shared spec.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset_one(&mut self, i: usize) -> Result<()> {
        let k = self.episodes_started[i];
        self.episodes_started[i] += 1;
        let seed = derive_seed(derive_seed(self.seed, i as u64), k);
        let mut row = self.obs.row_mut(i);
        let buf = row.as_slice_mut().expect("VecEnv obs rows are contiguous");
        self.envs[i].reset(seed, buf)?;
        self.ep_return[i] = 0.0;
        self.ep_cost[i] = 0.0;
        self.ep_len[i] = 0;
        self.ep_failure[i] = None;
        Ok(())
    }

    /// Resets every env and returns the batched observations.
    pub fn reset_all(&mut self) -> Result<ArrayView2<'_, f32>> {
        for i in 0..self.envs.len() {
            self.reset_one(i)?;
        }
        Ok(self.obs.view())
    }

    /// Steps every env with its row of `actions`; finished envs are reset automatically.
    pub fn step(&mut self, actions: ArrayView2<'_, f32>) -> Result<()> {
        if actions.nrows() != self.envs.len() || actions.ncols() != self.spec.act_dim {
            return Err(Error::DimMismatch {
                what: "VecEnv actions (rows x cols)".into(),
                expected: self.envs.len() * self.spec.act_dim,
                got: actions.nrows() * actions.ncols(),
            });
        }
        let Some(acts) = actions.as_slice() else {
            return Err(Error::DimMismatch {
                what: "VecEnv actions must be in standard (row-major) layout".into(),
                expected: self.spec.act_dim,
                got: 0,
            });
        };
        self.finished.clear();
        self.step_envs(acts);
        for i in 0..self.envs.len() {
            let r = std::mem::replace(&mut self.results[i], Ok(StepResult::default()))?;
            self.rewards[i] = r.reward;
            self.costs[i] = r.cost;
            self.terminated[i] = r.terminated;
            self.truncated[i] = r.truncated && !r.terminated;
            self.success[i] = r.success;
            self.ep_return[i] += r.reward;
            self.ep_cost[i] += r.cost;
            self.ep_len[i] += 1;
            self.ep_failure[i] = self.ep_failure[i].or(r.failure());
            if r.done() {
                self.finished.push(EpisodeSummary {
                    env_index: i,
                    ret: self.ep_return[i],
                    cost: self.ep_cost[i],
                    length: self.ep_len[i],
                    success: r.success,
                    failure: self.ep_cost[i] > 0.0,
                    failure_kind: self.ep_failure[i],
                });
                self.reset_one(i)?;
            } else {
                self.obs.row_mut(i).assign(&self.final_obs.row(i));
            }
        }
        Ok(())
    }

    /// One control step of every env into `final_obs` and `results`, in blocks of envs over
    /// [`VecEnv::step_threads`] threads.
    fn step_envs(&mut self, actions: &[f32]) {
        let (n, od, ad) = (self.envs.len(), self.spec.obs_dim, self.spec.act_dim);
        self.results.clear();
        self.results.resize_with(n, || Ok(StepResult::default()));
        let final_obs = self
            .final_obs
            .as_slice_mut()
            .expect("final_obs is contiguous");
        let block = n.div_ceil(self.step_threads);
        let run = |envs: &mut [Box<dyn Env>],
                   acts: &[f32],
                   obs: &mut [f32],
                   out: &mut [Result<StepResult>]| {
            for (((env, a), o), r) in envs
                .iter_mut()
                .zip(acts.chunks_exact(ad))
                .zip(obs.chunks_exact_mut(od))
                .zip(out.iter_mut())
            {
                *r = env.step(a, o);
            }
        };
        let mut blocks = self
            .envs
            .chunks_mut(block)
            .zip(actions.chunks(block * ad))
            .zip(final_obs.chunks_mut(block * od))
            .zip(self.results.chunks_mut(block));
        let first = blocks.next().expect("a VecEnv holds at least one env");
        std::thread::scope(|scope| {
            for (((envs, acts), obs), out) in blocks {
                scope.spawn(move || run(envs, acts, obs, out));
            }
            let (((envs, acts), obs), out) = first;
            run(envs, acts, obs, out);
        });
    }

    /// Current observations (after auto-reset for envs whose episode ended).
    pub fn obs(&self) -> ArrayView2<'_, f32> {
        self.obs.view()
    }
    /// Observation reached by the last step, before any auto-reset (row i = `obs` row i unless env i finished).
    pub fn final_obs(&self) -> ArrayView2<'_, f32> {
        self.final_obs.view()
    }
    /// Rewards of the last step.
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }
    /// Costs of the last step.
    pub fn costs(&self) -> &[f32] {
        &self.costs
    }
    /// Terminated flags of the last step.
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }
    /// Truncated flags of the last step (false where terminated).
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }
    /// Success flags of the last step.
    pub fn success(&self) -> &[bool] {
        &self.success
    }
    /// Episodes that ended during the last step.
    pub fn finished(&self) -> &[EpisodeSummary] {
        &self.finished
    }
    /// Access to one member env (e.g. to snapshot it).
    pub fn env_mut(&mut self, i: usize) -> &mut dyn Env {
        self.envs[i].as_mut()
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The kind of [`LineEnv`]'s failure.
    pub const LEFT_EDGE: FailureKind = FailureKind::from_static("left_edge");

    /// A 1-D point that must reach x = 1 without passing x < -1 (the failure). Used to test the
    /// generic machinery without a physics engine.
    pub struct LineEnv {
        spec: EnvSpec,
        x: f32,
        t: usize,
    }

    impl LineEnv {
        pub fn new() -> Self {
            Self {
                spec: EnvSpec {
                    name: "line".into(),
                    obs_dim: 1,
                    act_dim: 1,
                    action_low: vec![-1.0],
                    action_high: vec![1.0],
                    max_episode_steps: 10,
                    control_hz: 10.0,
                },
                x: 0.0,
                t: 0,
            }
        }
    }

    impl Env for LineEnv {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn reset(&mut self, seed: u64, obs_out: &mut [f32]) -> Result<()> {
            self.x = (seed % 5) as f32 * 0.1;
            self.t = 0;
            obs_out[0] = self.x;
            Ok(())
        }
        fn step(&mut self, action: &[f32], obs_out: &mut [f32]) -> Result<StepResult> {
            self.spec.check_action(action)?;
            self.x += action[0].clamp(-1.0, 1.0) * 0.5;
            self.t += 1;
            obs_out[0] = self.x;
            let failure = self.x < -1.0;
            let success = self.x >= 1.0;
            Ok(StepResult {
                reward: if success { 10.0 } else { -self.x.abs() },
                cost: failure as u8 as f32,
                failure_kind: failure.then_some(LEFT_EDGE),
                terminated: failure || success,
                truncated: self.t >= self.spec.max_episode_steps,
                success,
            })
        }
        fn snapshot(&self) -> Result<EnvSnapshot> {
            Ok(EnvSnapshot::new("line", (self.x, self.t)))
        }
        fn restore(&mut self, s: &EnvSnapshot, obs_out: &mut [f32]) -> Result<()> {
            let &(x, t) = s.state::<(f32, usize)>("line")?;
            self.x = x;
            self.t = t;
            obs_out[0] = x;
            Ok(())
        }
    }

    #[test]
    fn check_action_rejects_nan_and_wrong_length() {
        let e = LineEnv::new();
        let err = e.spec().check_action(&[f32::NAN]).unwrap_err().to_string();
        assert!(err.contains("not finite"), "{err}");
        let err = e.spec().check_action(&[0.0, 1.0]).unwrap_err().to_string();
        assert!(err.contains("expected 1 action values, got 2"), "{err}");
    }

    #[test]
    fn snapshot_of_other_type_is_refused() {
        let mut e = LineEnv::new();
        let wrong = EnvSnapshot::new("other", 3u8);
        let mut o = [0.0];
        let err = e.restore(&wrong, &mut o).unwrap_err().to_string();
        assert!(
            err.contains("`other` cannot be restored into `line`"),
            "{err}"
        );
    }

    #[test]
    fn vec_env_steps_the_same_on_any_number_of_threads() {
        let run = |threads: usize| {
            let envs: Vec<Box<dyn Env>> = (0..5)
                .map(|_| Box::new(LineEnv::new()) as Box<dyn Env>)
                .collect();
            let mut v = VecEnv::new(envs, 7).unwrap().with_step_threads(threads);
            v.reset_all().unwrap();
            let mut trace = Vec::new();
            for t in 0..40 {
                let a = Array2::from_shape_fn((5, 1), |(i, _)| {
                    ((i * 7 + t * 3) % 11) as f32 / 5.0 - 1.0
                });
                v.step(a.view()).unwrap();
                trace.extend(v.obs().iter().copied());
                trace.extend(v.final_obs().iter().copied());
                trace.extend_from_slice(v.rewards());
                trace.extend(v.finished().iter().map(|e| e.ret + e.env_index as f32));
            }
            (v.step_threads(), trace)
        };
        let (one, serial) = run(1);
        assert_eq!(one, 1);
        for threads in [2, 3, 9] {
            let (used, parallel) = run(threads);
            assert_eq!(used, threads.min(5));
            assert_eq!(parallel, serial, "{threads} threads");
        }
        // A failing env still surfaces its error, whichever thread stepped it.
        let envs: Vec<Box<dyn Env>> = (0..4)
            .map(|_| Box::new(LineEnv::new()) as Box<dyn Env>)
            .collect();
        let mut v = VecEnv::new(envs, 7).unwrap().with_step_threads(2);
        v.reset_all().unwrap();
        let mut a = Array2::zeros((4, 1));
        a[(3, 0)] = f32::NAN;
        let err = v.step(a.view()).unwrap_err().to_string();
        assert!(err.contains("not finite"), "{err}");
    }

    #[test]
    fn vec_env_auto_resets_and_reports_episodes() {
        let envs: Vec<Box<dyn Env>> = vec![Box::new(LineEnv::new()), Box::new(LineEnv::new())];
        let mut v = VecEnv::new(envs, 3).unwrap();
        v.reset_all().unwrap();
        let forward = Array2::from_elem((2, 1), 1.0f32);
        let mut finished = Vec::new();
        for _ in 0..2 {
            v.step(forward.view()).unwrap();
            finished.extend_from_slice(v.finished());
        }
        // From x0 in [0, 0.4], two steps of +0.5 always reach x >= 1: both envs finish successfully.
        assert_eq!(finished.len(), 2);
        assert!(finished
            .iter()
            .all(|e| e.success && !e.failure && e.failure_kind.is_none() && e.length == 2));
        // After the auto-reset, final_obs holds the terminal state and obs the reset state.
        assert!(v.final_obs()[(0, 0)] >= 1.0);
        assert!(v.obs()[(0, 0)] < 1.0);
        let back = Array2::from_elem((2, 1), -1.0f32);
        let mut fails = 0;
        for _ in 0..4 {
            v.step(back.view()).unwrap();
            fails += v.finished().iter().filter(|e| e.failure).count();
            assert!(v
                .finished()
                .iter()
                .all(|e| e.failure_kind == e.failure.then_some(LEFT_EDGE)));
        }
        assert_eq!(fails, 2);
    }

    #[test]
    fn a_failure_has_a_kind_and_only_a_failure_has_one() {
        let safe = StepResult {
            failure_kind: Some(LEFT_EDGE),
            ..StepResult::default()
        };
        assert_eq!(
            safe.failure(),
            None,
            "no cost, no failure, whatever the kind says"
        );
        let unnamed = StepResult {
            cost: 1.0,
            ..StepResult::default()
        };
        assert_eq!(unnamed.failure(), Some(FailureKind::CONSTRAINT));
        let named = StepResult {
            failure_kind: Some(LEFT_EDGE),
            ..unnamed
        };
        assert_eq!(named.failure(), Some(LEFT_EDGE));
        // Results recorded before kinds existed read back without one.
        let old: StepResult = serde_json::from_str(
            r#"{"reward":1.0,"cost":1.0,"terminated":true,"truncated":false,"success":false}"#,
        )
        .unwrap();
        assert_eq!(old.failure(), Some(FailureKind::CONSTRAINT));
    }
}
