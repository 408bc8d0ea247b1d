//! The FARL shield (paper §Online fine-tuning with recovery): each proposed task action, clipped
//! into the env's action box as the env will execute it, is rated by a [`SafetyCritic`] (C_H,
//! batched over the VecEnv); where C_H > ε_safe the executed action is the
//! [`RecoveryPolicy`]'s instead, and stays the recovery's for `hold_steps` more steps
//! ([`farl_core::ShieldConfig`]). Works with any critic and recovery, so the ablations (q-safe
//! critic, MPPI recovery) use the same code.

use farl_core::{Error, Policy, RecoveryPolicy, Result, SafetyCritic};
use ndarray::{ArrayView2, ArrayViewMut2};

/// A critic and a recovery policy with preallocated batch buffers and an intervention counter.
pub struct Shield {
    critic: Box<dyn SafetyCritic>,
    recovery: Box<dyn RecoveryPolicy>,
    hold_steps: usize,
    release_fraction: f32,
    /// The env's action box (per dimension low, high): proposals are rated as the env will
    /// execute them, clipped into it.
    action_bounds: Option<(Vec<f32>, Vec<f32>)>,
    /// The proposals as the env executes them (clipped), the rows the critic rates.
    rated: ndarray::Array2<f32>,
    /// Per row: steps the recovery keeps control after its last alarm.
    hold_left: Vec<usize>,
    /// Per row: the recovery had control on the last step.
    engaged: Vec<bool>,
    risk: Vec<f32>,
    rec_rows: Vec<usize>,
    rec_obs: Vec<f32>,
    rec_actions: Vec<f32>,
    ended: Vec<bool>,
    interventions: u64,
    checked: u64,
}

impl Shield {
    /// Combines a critic and a recovery policy under the paper's per-step rule (no hold).
    pub fn new(critic: Box<dyn SafetyCritic>, recovery: Box<dyn RecoveryPolicy>) -> Self {
        Self {
            critic,
            recovery,
            hold_steps: 0,
            release_fraction: 1.0,
            action_bounds: None,
            rated: ndarray::Array2::zeros((0, 0)),
            hold_left: Vec::new(),
            engaged: Vec::new(),
            risk: Vec::new(),
            rec_rows: Vec::new(),
            rec_obs: Vec::new(),
            rec_actions: Vec::new(),
            ended: Vec::new(),
            interventions: 0,
            checked: 0,
        }
    }

    /// After an alarm, the recovery keeps control for `steps` more steps of that row.
    pub fn with_hold_steps(mut self, steps: usize) -> Self {
        self.hold_steps = steps;
        self
    }

    /// Once the recovery has control of a row, it keeps it while C_H of the task's proposal
    /// stays above `fraction · ε_safe` (hysteresis; 1 is the per-step rule). Unlike a fixed
    /// hold, a take-over ends as soon as the critic sees the danger gone.
    pub fn with_release_fraction(mut self, fraction: f32) -> Self {
        self.release_fraction = fraction;
        self
    }

    /// Rates each proposal clipped into `[low, high]` (per dimension), the action the env will
    /// execute: the critic learned from executed, clipped actions, and a sampled proposal
    /// beyond the box says nothing more than the box's edge. Without bounds (the default)
    /// proposals are rated as they are.
    pub fn with_action_bounds(mut self, low: Vec<f32>, high: Vec<f32>) -> Self {
        self.action_bounds = Some((low, high));
        self
    }

    /// Ends the holds of the rows whose episode just ended (`terminated[i] || truncated[i]`), so
    /// the recovery does not start the next episode. Call it after every vectorised step.
    pub fn end_episodes(&mut self, terminated: &[bool], truncated: &[bool]) {
        self.ended.clear();
        self.ended
            .extend(terminated.iter().zip(truncated).map(|(&te, &tr)| te || tr));
        for ((h, g), &e) in self
            .hold_left
            .iter_mut()
            .zip(&mut self.engaged)
            .zip(&self.ended)
        {
            if e {
                *h = 0;
                *g = false;
            }
        }
        self.recovery.end_env_episodes(&self.ended);
    }

    /// The critic (e.g. to change ε_safe).
    pub fn critic_mut(&mut self) -> &mut dyn SafetyCritic {
        self.critic.as_mut()
    }

    /// Risks computed by the last [`Shield::filter`] call, one per row.
    pub fn last_risk(&self) -> &[f32] {
        &self.risk
    }

    /// Total actions replaced so far.
    pub fn interventions(&self) -> u64 {
        self.interventions
    }

    /// Total actions checked so far.
    pub fn checked(&self) -> u64 {
        self.checked
    }

    /// Rates every proposed action and writes the executed ones: the recovery action where
    /// C_H > ε_safe or a hold is running, the proposal elsewhere. `shielded[i]` says which.
    /// Returns the number of replaced actions in this batch.
    pub fn filter(
        &mut self,
        obs: ArrayView2<'_, f32>,
        proposed: ArrayView2<'_, f32>,
        task_policy: &dyn Policy,
        mut executed: ArrayViewMut2<'_, f32>,
        shielded: &mut [bool],
    ) -> Result<usize> {
        let (n, act_dim) = proposed.dim();
        if obs.nrows() != n || executed.dim() != (n, act_dim) || shielded.len() != n {
            return Err(Error::DimMismatch {
                what: "shield batch rows (obs, proposed, executed, flags)".into(),
                expected: n,
                got: obs.nrows(),
            });
        }
        if self.risk.len() != n {
            self.risk.resize(n, 0.0);
            self.hold_left.clear();
            self.hold_left.resize(n, 0);
            self.engaged.clear();
            self.engaged.resize(n, false);
        }
        let rated = match &self.action_bounds {
            Some((low, high)) if low.len() == act_dim && high.len() == act_dim => {
                if self.rated.dim() != (n, act_dim) {
                    self.rated = ndarray::Array2::zeros((n, act_dim));
                }
                for (mut dst, src) in self.rated.rows_mut().into_iter().zip(proposed.rows()) {
                    for (j, (d, &a)) in dst.iter_mut().zip(src.iter()).enumerate() {
                        *d = a.clamp(low[j], high[j]);
                    }
                }
                self.rated.view()
            }
            Some((low, _)) => {
                return Err(Error::DimMismatch {
                    what: "shield action bounds".into(),
                    expected: act_dim,
                    got: low.len(),
                })
            }
            None => proposed,
        };
        self.critic
            .risk_batch(obs, rated, task_policy, &mut self.risk)?;
        let eps = self.critic.threshold();
        let mut replaced = 0;
        for (i, flag) in shielded.iter_mut().enumerate() {
            // A NaN risk is treated as unsafe: a broken critic must not let actions through unchecked.
            let r = self.risk[i];
            let alarm =
                r.is_nan() || r > eps || (self.engaged[i] && r > self.release_fraction * eps);
            let hold = &mut self.hold_left[i];
            *flag = alarm || *hold > 0;
            self.engaged[i] = *flag;
            *hold = if alarm {
                self.hold_steps
            } else {
                hold.saturating_sub(1)
            };
            replaced += *flag as usize;
        }
        executed.assign(&proposed);
        // Only the flagged rows go to the recovery: a sampling planner (MPPI: 512 sequences per
        // row) costs in proportion to its rows, and with 4–16 envs usually one is flagged. It is
        // called on every step, with no rows too, so a planner knows whose plan is still current.
        let obs_dim = obs.ncols();
        self.rec_rows.clear();
        self.rec_rows.extend((0..n).filter(|&i| shielded[i]));
        self.rec_obs.clear();
        for &i in &self.rec_rows {
            self.rec_obs.extend(obs.row(i).iter().copied());
        }
        self.rec_actions.clear();
        self.rec_actions.resize(replaced * act_dim, 0.0);
        let rec_obs =
            ArrayView2::from_shape((replaced, obs_dim), &self.rec_obs[..]).expect("rows × obs_dim");
        let rec_act = ArrayViewMut2::from_shape((replaced, act_dim), &mut self.rec_actions[..])
            .expect("rows × act_dim");
        self.recovery
            .recover_env_rows(rec_obs, &self.rec_rows, task_policy, rec_act)?;
        for (k, &i) in self.rec_rows.iter().enumerate() {
            for j in 0..act_dim {
                executed[(i, j)] = self.rec_actions[k * act_dim + j];
            }
        }
        self.interventions += replaced as u64;
        self.checked += n as u64;
        Ok(replaced)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use farl_core::ActMode;
    use ndarray::{array, Array2};

    /// Risk = obs[0], so a test controls it exactly.
    pub struct ObsRiskCritic {
        pub eps: f32,
    }
    impl SafetyCritic for ObsRiskCritic {
        fn threshold(&self) -> f32 {
            self.eps
        }
        fn set_threshold(&mut self, e: f32) {
            self.eps = e;
        }
        fn risk_batch(
            &mut self,
            obs: ArrayView2<'_, f32>,
            _a: ArrayView2<'_, f32>,
            _p: &dyn Policy,
            out: &mut [f32],
        ) -> Result<()> {
            for (o, r) in obs.rows().into_iter().zip(out.iter_mut()) {
                *r = o[0];
            }
            Ok(())
        }
    }

    /// Always recovers with action −1.
    pub struct BackOff;
    impl RecoveryPolicy for BackOff {
        fn recover_batch(
            &mut self,
            _obs: ArrayView2<'_, f32>,
            _p: &dyn Policy,
            mut out: ArrayViewMut2<'_, f32>,
        ) -> Result<()> {
            out.fill(-1.0);
            Ok(())
        }
    }

    pub struct Zero;
    impl Policy for Zero {
        fn obs_dim(&self) -> usize {
            1
        }
        fn act_dim(&self) -> usize {
            1
        }
        fn act(
            &self,
            _: &[f32],
            _: ActMode,
            _: &mut dyn rand::RngCore,
            a: &mut [f32],
        ) -> Result<()> {
            a.fill(0.0);
            Ok(())
        }
    }

    /// Risk = |a|: how hard the action pushes.
    struct ActionRiskCritic;
    impl SafetyCritic for ActionRiskCritic {
        fn threshold(&self) -> f32 {
            1.5
        }
        fn set_threshold(&mut self, _: f32) {}
        fn risk_batch(
            &mut self,
            _obs: ArrayView2<'_, f32>,
            a: ArrayView2<'_, f32>,
            _p: &dyn Policy,
            out: &mut [f32],
        ) -> Result<()> {
            for (a, r) in a.rows().into_iter().zip(out.iter_mut()) {
                *r = a[0].abs();
            }
            Ok(())
        }
    }

    #[test]
    fn proposals_are_rated_as_the_env_executes_them_clipped_into_its_box() {
        let obs = array![[0.0f32], [0.0], [0.0]];
        // 3.0 and −2.0 lie beyond the env's box [−1, 1]: the env executes ±1, risk 1 < 1.5.
        let proposed = array![[3.0f32], [-2.0], [0.5]];
        let run = |shield: &mut Shield| {
            let mut exec = Array2::zeros((3, 1));
            let mut flags = [false; 3];
            shield
                .filter(
                    obs.view(),
                    proposed.view(),
                    &Zero,
                    exec.view_mut(),
                    &mut flags,
                )
                .unwrap();
            (flags, shield.last_risk().to_vec(), exec)
        };
        let mut bounded = Shield::new(Box::new(ActionRiskCritic), Box::new(BackOff))
            .with_action_bounds(vec![-1.0], vec![1.0]);
        let (flags, risk, exec) = run(&mut bounded);
        assert_eq!(flags, [false, false, false]);
        assert_eq!(risk, [1.0, 1.0, 0.5]);
        // What the learner sees as executed is still its own sample (the env clips it).
        assert_eq!(exec, proposed);
        let mut unbounded = Shield::new(Box::new(ActionRiskCritic), Box::new(BackOff));
        let (flags, _, _) = run(&mut unbounded);
        assert_eq!(
            flags,
            [true, true, false],
            "rated unclipped, they look risky"
        );
        let mut wrong = Shield::new(Box::new(ActionRiskCritic), Box::new(BackOff))
            .with_action_bounds(vec![-1.0, -1.0], vec![1.0, 1.0]);
        let mut exec = Array2::zeros((3, 1));
        let err = wrong
            .filter(
                obs.view(),
                proposed.view(),
                &Zero,
                exec.view_mut(),
                &mut [false; 3],
            )
            .unwrap_err()
            .to_string();
        assert!(err.contains("action bounds"), "{err}");
    }

    #[test]
    fn replaces_risky_actions_and_keeps_safe_ones() {
        let mut s = Shield::new(Box::new(ObsRiskCritic { eps: 0.3 }), Box::new(BackOff));
        let obs = array![[0.1f32], [0.9], [0.3], [f32::NAN]];
        let proposed = array![[0.5f32], [0.5], [0.5], [0.5]];
        let mut exec = Array2::zeros((4, 1));
        let mut flags = [false; 4];
        let k = s
            .filter(
                obs.view(),
                proposed.view(),
                &Zero,
                exec.view_mut(),
                &mut flags,
            )
            .unwrap();
        assert_eq!(k, 2);
        // 0.1 < ε keeps; 0.9 > ε replaces; 0.3 = ε keeps (strictly above is unsafe); NaN replaces.
        assert_eq!(flags, [false, true, false, true]);
        assert_eq!(exec, array![[0.5], [-1.0], [0.5], [-1.0]]);
        assert_eq!((s.interventions(), s.checked()), (2, 4));
        s.critic_mut().set_threshold(0.05);
        s.filter(
            obs.view(),
            proposed.view(),
            &Zero,
            exec.view_mut(),
            &mut flags,
        )
        .unwrap();
        assert_eq!(flags, [true, true, true, true]);
    }

    /// Acts with −10·obs[0] and remembers how many rows it was asked for.
    struct Echo(std::sync::Arc<std::sync::Mutex<Vec<usize>>>);
    impl RecoveryPolicy for Echo {
        fn recover_batch(
            &mut self,
            obs: ArrayView2<'_, f32>,
            _p: &dyn Policy,
            mut out: ArrayViewMut2<'_, f32>,
        ) -> Result<()> {
            self.0.lock().unwrap().push(obs.nrows());
            for (o, mut a) in obs.rows().into_iter().zip(out.rows_mut()) {
                a[0] = -10.0 * o[0];
            }
            Ok(())
        }
    }

    #[test]
    fn only_flagged_rows_reach_the_recovery_and_come_back_to_their_envs() {
        let calls = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let mut s = Shield::new(
            Box::new(ObsRiskCritic { eps: 0.5 }),
            Box::new(Echo(calls.clone())),
        );
        let obs = array![[0.1f32], [0.7], [0.2], [0.9], [0.4]];
        let proposed = array![[0.5f32], [0.5], [0.5], [0.5], [0.5]];
        let mut exec = Array2::zeros((5, 1));
        let mut flags = [false; 5];
        let mut run = |s: &mut Shield, obs: &Array2<f32>| {
            s.filter(
                obs.view(),
                proposed.view(),
                &Zero,
                exec.view_mut(),
                &mut flags,
            )
            .unwrap();
            exec.clone()
        };
        assert_eq!(
            run(&mut s, &obs),
            array![[0.5], [-7.0], [0.5], [-9.0], [0.5]]
        );
        // Nothing flagged: the recovery is not called at all.
        run(&mut s, &array![[0.1f32], [0.2], [0.3], [0.4], [0.0]]);
        assert_eq!(*calls.lock().unwrap(), vec![2]);
    }

    /// What a stateful recovery is told: each step's env rows, and the episode ends.
    #[derive(Default)]
    struct Told {
        rows: Vec<Vec<usize>>,
        ended: Vec<Vec<bool>>,
    }
    struct Recorder(std::sync::Arc<std::sync::Mutex<Told>>);
    impl RecoveryPolicy for Recorder {
        fn recover_batch(
            &mut self,
            _: ArrayView2<'_, f32>,
            _: &dyn Policy,
            _: ArrayViewMut2<'_, f32>,
        ) -> Result<()> {
            panic!("the shield goes through recover_env_rows");
        }
        fn recover_env_rows(
            &mut self,
            obs: ArrayView2<'_, f32>,
            env_rows: &[usize],
            _: &dyn Policy,
            mut out: ArrayViewMut2<'_, f32>,
        ) -> Result<()> {
            assert_eq!(obs.nrows(), env_rows.len());
            self.0.lock().unwrap().rows.push(env_rows.to_vec());
            out.fill(-1.0);
            Ok(())
        }
        fn end_env_episodes(&mut self, ended: &[bool]) {
            self.0.lock().unwrap().ended.push(ended.to_vec());
        }
    }

    #[test]
    fn a_stateful_recovery_hears_of_every_step_and_every_episode_end() {
        let told = std::sync::Arc::new(std::sync::Mutex::new(Told::default()));
        let mut s = Shield::new(
            Box::new(ObsRiskCritic { eps: 0.5 }),
            Box::new(Recorder(told.clone())),
        );
        let proposed = array![[0.5f32], [0.5], [0.5]];
        let mut exec = Array2::zeros((3, 1));
        let mut flags = [false; 3];
        for risks in [[0.9f32, 0.1, 0.8], [0.1, 0.1, 0.1], [0.1, 0.9, 0.1]] {
            let obs = Array2::from_shape_vec((3, 1), risks.to_vec()).unwrap();
            s.filter(
                obs.view(),
                proposed.view(),
                &Zero,
                exec.view_mut(),
                &mut flags,
            )
            .unwrap();
        }
        assert_eq!(exec, array![[0.5], [-1.0], [0.5]]);
        s.end_episodes(&[false, true, false], &[true, false, false]);
        let told = told.lock().unwrap();
        // The quiet step is reported too (no rows), so a planner knows whose plan went stale.
        assert_eq!(told.rows, vec![vec![0, 2], vec![], vec![1]]);
        assert_eq!(told.ended, vec![vec![true, true, false]]);
    }

    #[test]
    fn a_hold_keeps_the_recovery_in_control_after_an_alarm_until_the_episode_ends() {
        let mut s =
            Shield::new(Box::new(ObsRiskCritic { eps: 0.5 }), Box::new(BackOff)).with_hold_steps(2);
        let proposed = array![[0.5f32], [0.5]];
        let mut exec = Array2::zeros((2, 1));
        let mut flags = [false; 2];
        let mut step = |s: &mut Shield, risk0: f32, risk1: f32| {
            s.filter(
                array![[risk0], [risk1]].view(),
                proposed.view(),
                &Zero,
                exec.view_mut(),
                &mut flags,
            )
            .unwrap();
            flags
        };
        // Row 0 alarms once, then is rated safe: the recovery keeps it for 2 more steps.
        assert_eq!(step(&mut s, 0.9, 0.0), [true, false]);
        assert_eq!(step(&mut s, 0.1, 0.0), [true, false]);
        assert_eq!(step(&mut s, 0.1, 0.0), [true, false]);
        assert_eq!(step(&mut s, 0.1, 0.0), [false, false]);
        // A new alarm restarts the hold; an episode end cancels it.
        assert_eq!(step(&mut s, 0.9, 0.9), [true, true]);
        s.end_episodes(&[true, false], &[false, false]);
        assert_eq!(step(&mut s, 0.1, 0.1), [false, true]);
        s.end_episodes(&[false, false], &[false, true]);
        assert_eq!(step(&mut s, 0.1, 0.1), [false, false]);
        assert_eq!(s.interventions(), 6);
    }

    #[test]
    fn with_hysteresis_the_recovery_keeps_control_until_the_risk_falls_below_the_release_level() {
        let mut s = Shield::new(Box::new(ObsRiskCritic { eps: 0.5 }), Box::new(BackOff))
            .with_release_fraction(0.4);
        let proposed = array![[0.5f32]];
        let mut exec = Array2::zeros((1, 1));
        let mut flags = [false; 1];
        let mut step = |s: &mut Shield, risk: f32| {
            s.filter(
                array![[risk]].view(),
                proposed.view(),
                &Zero,
                exec.view_mut(),
                &mut flags,
            )
            .unwrap();
            flags[0]
        };
        // Below ε but above 0.4·ε: not an alarm on its own ...
        assert!(!step(&mut s, 0.3));
        // ... but it keeps a take-over going, until the risk drops under 0.2.
        assert!(step(&mut s, 0.6));
        assert!(step(&mut s, 0.3));
        assert!(step(&mut s, 0.21));
        assert!(!step(&mut s, 0.19));
        assert!(!step(&mut s, 0.3));
        // An episode end releases it too.
        assert!(step(&mut s, 0.6));
        s.end_episodes(&[true], &[false]);
        assert!(!step(&mut s, 0.3));
    }
}
