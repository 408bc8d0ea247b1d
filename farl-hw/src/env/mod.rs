//! `RobotEnv`: a [`Robot`] + a [`StateEstimator`] + the task it scores, stepped at
//! the task's rate (5 Hz for the Franka twins), is a [`farl_core::Env`]. Actions are task-frame
//! hand velocities; the arm runs them through its 1 kHz safety chain while the orientation is held.
//! After a failure the [`Operator`] resets the scene before the next episode and the intervention
//! is counted. This is how FARL fine-tunes on hardware with the same code as in simulation: the
//! `robot` env plugin ([`plugin`]) builds one from a config section, so `farl finetune --config`
//! runs the shielded loop on an arm.

pub mod estimator;
pub mod operator;
pub mod perception;
pub mod plugin;

pub use estimator::{StateEstimator, TaskFrame, TwinScene};
pub use operator::{AutoOperator, MockSceneOperator, Operator, TerminalOperator};
pub use perception::{PerceivedScene, PerceptionConfig};
pub use plugin::RobotEnvPluginConfig;

use farl_core::{
    CartesianVelocityConfig, Env, EnvSnapshot, EnvSpec, Error, MotionHandle, Result, Robot,
    RobotError, StepResult, Twist,
};
use nalgebra::{UnitQuaternion, Vector3};

/// Options of a [`RobotEnv`].
#[derive(Clone, Debug)]
pub struct RobotEnvConfig {
    /// Motion options (default: [`CartesianVelocityConfig::default`]); the workspace box is
    /// replaced by the task's workspace (mapped to the base frame, plus `box_margin`).
    pub motion: CartesianVelocityConfig,
    /// Slack around the task workspace for the arm's hard box, m (default 0.03).
    pub box_margin: f64,
    /// Where the arm can work with the hand pointing down (base frame); the hard box is the
    /// task workspace intersected with it. The default, x 0.30–0.78, y ±0.32, z 0.03–0.60 m,
    /// fits a Panda: closer than 0.30 m to the
    /// base the DLS solution runs into joint limits, beyond ~0.78 m it nears the stretched
    /// singularity.
    pub reach: (Vector3<f64>, Vector3<f64>),
    /// Homing ends when the hand is this close to the start, m (default 0.005).
    pub homing_tolerance: f64,
    /// Homing gives up after this much robot time, s (default 20).
    pub homing_timeout: f64,
    /// Proportional gain of homing, 1/s (default 2).
    pub homing_gain: f64,
    /// Proportional gain of the orientation hold, 1/s (default 2).
    pub orientation_gain: f64,
    /// Tries at homing before a reset gives up, each after recovering from the reflex that
    /// ended the last (default 3): a reflex while homing is recovered automatically.
    pub homing_attempts: usize,
    /// A reflex during an episode cuts the episode (the step returns `truncated`, with the last
    /// observation, and the next reset recovers the arm and has the scene looked at) instead of
    /// failing the step with the robot error (default true: a fine-tuning session goes on).
    pub reflex_ends_episode: bool,
}

impl Default for RobotEnvConfig {
    fn default() -> Self {
        Self {
            motion: CartesianVelocityConfig::default(),
            box_margin: 0.03,
            reach: (
                Vector3::new(0.30, -0.32, 0.03),
                Vector3::new(0.78, 0.32, 0.60),
            ),
            homing_tolerance: 0.005,
            homing_timeout: 20.0,
            homing_gain: 2.0,
            orientation_gain: 2.0,
            homing_attempts: 3,
            reflex_ends_episode: true,
        }
    }
}

/// A robot + estimator + task as an [`Env`].
pub struct RobotEnv {
    robot: Box<dyn Robot>,
    estimator: Box<dyn StateEstimator>,
    operator: Box<dyn Operator>,
    frame: TaskFrame,
    cfg: RobotEnvConfig,
    spec: EnvSpec,
    motion: Option<Box<dyn MotionHandle>>,
    home_orientation: Option<UnitQuaternion<f64>>,
    pending_intervention: Option<String>,
    episodes: usize,
    interventions: usize,
    reflexes_recovered: usize,
    in_episode: bool,
    last_obs: Vec<f32>,
}

impl RobotEnv {
    /// Connects the robot and wires the parts together.
    pub fn new(
        mut robot: Box<dyn Robot>,
        estimator: Box<dyn StateEstimator>,
        operator: Box<dyn Operator>,
        frame: TaskFrame,
        mut cfg: RobotEnvConfig,
    ) -> Result<Self> {
        robot.connect()?;
        let (lo, hi) = estimator.workspace();
        let (a, b) = (frame.to_base(&lo), frame.to_base(&hi));
        let m = Vector3::repeat(cfg.box_margin);
        cfg.motion.workspace_min = (a.inf(&b) - m).sup(&cfg.reach.0);
        cfg.motion.workspace_max = (a.sup(&b) + m).inf(&cfg.reach.1);
        if (0..3).any(|k| cfg.motion.workspace_min[k] >= cfg.motion.workspace_max[k]) {
            return Err(Error::Config {
                context: "RobotEnv".into(),
                message: format!(
                    "task workspace {:?}..{:?} (base frame) does not overlap the arm's reach {:?}..{:?}",
                    a.inf(&b).as_slice(),
                    a.sup(&b).as_slice(),
                    cfg.reach.0.as_slice(),
                    cfg.reach.1.as_slice()
                ),
            });
        }
        cfg.motion.policy_hz = estimator.spec().control_hz as f64;
        // The task it scores, so pre-training for that task is accepted for it.
        let spec = estimator.spec().clone();
        let obs_dim = spec.obs_dim;
        Ok(Self {
            robot,
            estimator,
            operator,
            frame,
            cfg,
            spec,
            motion: None,
            home_orientation: None,
            pending_intervention: None,
            episodes: 0,
            interventions: 0,
            reflexes_recovered: 0,
            in_episode: false,
            last_obs: vec![0.0; obs_dim],
        })
    }

    /// Scene resets the operator performed so far.
    pub fn interventions(&self) -> usize {
        self.interventions
    }

    /// Episodes started so far.
    pub fn episodes(&self) -> usize {
        self.episodes
    }

    /// The robot (e.g. to read its state).
    pub fn robot_mut(&mut self) -> &mut dyn Robot {
        self.robot.as_mut()
    }

    /// Stops the motion cleanly (call before dropping on a real robot).
    pub fn close(&mut self) -> Result<()> {
        if let Some(mut m) = self.motion.take() {
            m.stop()?;
            m.join()?;
        }
        Ok(())
    }

    fn period(&self) -> f64 {
        1.0 / self.spec.control_hz as f64
    }

    /// A motion that is running, starting (and recovering the arm for) a new one if needed.
    fn ensure_motion(&mut self) -> Result<()> {
        if let Some(m) = &self.motion {
            if m.poll_error().is_none() {
                return Ok(());
            }
        }
        if let Some(m) = self.motion.take() {
            // The old motion already ended with an error that was reported when it happened.
            let _ = m.join();
        }
        let state = self.robot.read_state()?;
        if state.mode != farl_core::ArmMode::Idle {
            self.robot.recover()?;
        }
        let state = self.robot.read_state()?;
        self.home_orientation.get_or_insert(state.ee_pose.rotation);
        self.motion = Some(self.robot.start_cartesian_velocity(&self.cfg.motion)?);
        Ok(())
    }

    fn hand_task(&mut self) -> Result<(Vector3<f64>, UnitQuaternion<f64>)> {
        let s = self.robot.read_state()?;
        Ok((
            self.frame.to_task(&s.ee_pose.translation.vector),
            s.ee_pose.rotation,
        ))
    }

    /// Base-frame twist for a task-frame velocity, holding the home orientation.
    fn twist(&self, v_task: &Vector3<f64>, rotation: &UnitQuaternion<f64>) -> Twist {
        let home = self.home_orientation.unwrap_or(*rotation);
        let mut w = (home * rotation.inverse()).scaled_axis() * self.cfg.orientation_gain;
        let wn = w.norm();
        if wn > 0.3 {
            w *= 0.3 / wn;
        }
        Twist {
            linear: self.frame.vector_to_base(v_task),
            angular: w,
        }
    }

    fn command(&mut self, twist: Twist) -> Result<()> {
        let m = self
            .motion
            .as_ref()
            .ok_or_else(|| Error::Robot(RobotError::InvalidCommand("no motion running".into())))?;
        m.set_target(twist)?;
        self.robot.wait_for(self.period())?;
        if let Some(e) = self.motion.as_ref().and_then(|m| m.poll_error()) {
            return Err(e.into());
        }
        Ok(())
    }

    /// Homes the hand, recovering the arm and trying again after a reflex (up to
    /// [`RobotEnvConfig::homing_attempts`] tries).
    fn home_recovering(&mut self) -> Result<Vector3<f64>> {
        let mut tries = 0;
        loop {
            tries += 1;
            match self.ensure_motion().and_then(|()| self.home()) {
                Err(Error::Robot(RobotError::Reflex { .. }))
                    if tries < self.cfg.homing_attempts =>
                {
                    // `ensure_motion` recovers the arm and starts a new motion.
                    self.reflexes_recovered += 1;
                }
                other => return other,
            }
        }
    }

    /// Reflexes recovered so far: during homing, and those that cut an episode.
    pub fn reflexes_recovered(&self) -> usize {
        self.reflexes_recovered
    }

    /// The step a reflex cut short: the episode ends here, truncated, on the last observation
    /// (the arm did not finish the step); the next reset recovers the arm.
    fn cut_by_reflex(&mut self, reasons: Vec<String>, obs_out: &mut [f32]) -> StepResult {
        self.note_robot_error(Error::Robot(RobotError::Reflex { reasons }));
        self.reflexes_recovered += 1;
        obs_out.copy_from_slice(&self.last_obs);
        StepResult {
            reward: 0.0,
            cost: 0.0,
            failure_kind: None,
            terminated: false,
            truncated: true,
            success: false,
        }
    }

    /// Drives the hand to the estimator's start pose.
    fn home(&mut self) -> Result<Vector3<f64>> {
        let start = self.estimator.hand_start();
        let speed = self.estimator.speed_per_action();
        let steps = (self.cfg.homing_timeout / self.period()).ceil() as usize;
        for _ in 0..steps {
            let (hand, rot) = self.hand_task()?;
            let err = start - hand;
            if err.norm() < self.cfg.homing_tolerance {
                // Let the ramp-down finish so the episode starts at rest.
                let t = self.twist(&Vector3::zeros(), &rot);
                self.command(t)?;
                return Ok(self.hand_task()?.0);
            }
            let mut v = err * self.cfg.homing_gain;
            if v.norm() > speed {
                v *= speed / v.norm();
            }
            let t = self.twist(&v, &rot);
            self.command(t)?;
        }
        Err(Error::Robot(RobotError::InvalidCommand(format!(
            "homing did not reach {:?} within {} s",
            start.as_slice(),
            self.cfg.homing_timeout
        ))))
    }

    /// The scene is unknown (stale or bad perception): the hand stops, the episode ends, and a
    /// person looks at the scene before the next.
    fn stop_on_estimator_error(&mut self, e: Error) -> Error {
        if let Some(m) = &self.motion {
            let _ = m.set_target(Twist::zero());
        }
        self.note_robot_error(e)
    }

    fn note_robot_error(&mut self, e: Error) -> Error {
        // Someone has to look at the arm and the scene before the next episode.
        self.pending_intervention = Some(e.to_string());
        self.in_episode = false;
        e
    }
}

impl Env for RobotEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs_out: &mut [f32]) -> Result<()> {
        self.spec.check_obs_buffer(obs_out)?;
        if let Some(reason) = self.pending_intervention.take() {
            self.operator.reset_scene(self.episodes, &reason)?;
            self.interventions += 1;
        }
        let hand = self
            .home_recovering()
            .map_err(|e| self.note_robot_error(e))?;
        self.operator.prepare_episode(self.episodes, seed)?;
        self.estimator.reset(seed, hand, obs_out)?;
        self.last_obs.copy_from_slice(obs_out);
        self.episodes += 1;
        self.in_episode = true;
        Ok(())
    }

    fn step(&mut self, action: &[f32], obs_out: &mut [f32]) -> Result<StepResult> {
        self.spec.check_action(action)?;
        self.spec.check_obs_buffer(obs_out)?;
        if !self.in_episode {
            return Err(Error::InvalidAction {
                env: self.spec.name.clone(),
                reason: "step outside an episode; call reset".into(),
            });
        }
        let speed = self.estimator.speed_per_action();
        let v = Vector3::new(
            action[0].clamp(-1.0, 1.0) as f64,
            action[1].clamp(-1.0, 1.0) as f64,
            action[2].clamp(-1.0, 1.0) as f64,
        ) * speed;
        // The arm moves only on a current estimate of the scene.
        self.estimator
            .check_fresh()
            .map_err(|e| self.stop_on_estimator_error(e))?;
        let moved = (|| {
            let (_, rot) = self.hand_task()?;
            let t = self.twist(&v, &rot);
            self.command(t)?;
            self.hand_task()
        })();
        let (hand, _) = match moved {
            Ok(m) => m,
            Err(Error::Robot(RobotError::Reflex { reasons })) if self.cfg.reflex_ends_episode => {
                return Ok(self.cut_by_reflex(reasons, obs_out));
            }
            Err(e) => return Err(self.note_robot_error(e)),
        };
        let r = self
            .estimator
            .update(hand, obs_out)
            .map_err(|e| self.stop_on_estimator_error(e))?;
        self.last_obs.copy_from_slice(obs_out);
        if let Some(kind) = r.failure().filter(|_| self.pending_intervention.is_none()) {
            self.pending_intervention = Some(format!("constraint violated ({kind})"));
        }
        if r.done() {
            self.in_episode = false;
            // Hold still between episodes.
            if let Some(m) = &self.motion {
                let _ = m.set_target(Twist::zero());
            }
        }
        Ok(r)
    }

    fn snapshot(&self) -> Result<EnvSnapshot> {
        Err(Error::Unsupported {
            component: self.spec.name.clone(),
            operation: "snapshot (the physical world cannot be saved)".into(),
        })
    }

    fn restore(&mut self, _snapshot: &EnvSnapshot, _obs_out: &mut [f32]) -> Result<()> {
        Err(Error::Unsupported {
            component: self.spec.name.clone(),
            operation: "restore".into(),
        })
    }

    /// One arm, one env.
    fn max_parallel(&self) -> Option<usize> {
        Some(1)
    }
}

impl Drop for RobotEnv {
    fn drop(&mut self) {
        let _ = self.close();
    }
}
