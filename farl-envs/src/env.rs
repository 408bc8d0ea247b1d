//! [`FailureBench`]: one task as a `farl_core::Env`.

use farl_core::rng::{rng_from_seed, FarlRng};
use farl_core::{Env, EnvSnapshot, EnvSpec, FailureKind, Result, StepResult};
use rapier3d::prelude::Vector;
use serde::{Deserialize, Serialize};

use crate::control::Control;
use crate::error::EnvError;
use crate::franka;
use crate::scene::{PhysicsState, Placement, Scene, PHYSICS_DT};
use crate::tasks::reward::{RewardMargins, TCP_OFFSET};
use crate::tasks::{Layout, Task, HAND_START};

/// Observation length of the simulated tasks (MetaWorld's 39-D layout).
pub const SIM_OBS_DIM: usize = 39;
/// Action length of the simulated tasks: hand xyz delta and gripper.
pub const SIM_ACT_DIM: usize = 4;
/// Physics steps per control step of the simulated tasks (5 × 2.5 ms = 80 Hz).
pub const SIM_SUBSTEPS: usize = 5;
/// Hand motion of a unit action per control step (m).
pub const SIM_ACTION_SCALE: f32 = 0.01;
/// Mocap bounds of the simulated tasks' hand.
pub const SIM_HAND_LOW: Vector = Vector::new(-0.5, 0.40, 0.05);
/// Upper mocap bound.
pub const SIM_HAND_HIGH: Vector = Vector::new(0.5, 1.0, 0.5);
/// Episode length of the simulated tasks.
pub const SIM_MAX_EPISODE_STEPS: usize = 500;
/// Observation dimensions that echo the previous action: the simulated tasks' previous hand
/// position and gripper (the mocap hand moves exactly by the last action, noise included). A
/// policy cloned from noisy demos that reads them learns to repeat its last move, and keeps a
/// wrong heading instead of correcting it (causal confusion, de Haan et al. 2019): on
/// fragile-push-wall the clones pushed the puck nearly straight at the wall. The Franka twins'
/// observation carries no previous hand position, so nothing there.
pub fn action_echo_dims(task: Task) -> std::ops::Range<usize> {
    match task.control() {
        Control::Mocap => FRAME..FRAME + 4,
        Control::Velocity => 0..0,
    }
}

/// Per-step values of the 39-D observation (current and previous step each take 18).
const FRAME: usize = 18;
const HAND_MAX_SPEED: f32 = 1.5;
/// The mocap target may lead the hand by at most this much (m), so a blocked hand does not wind
/// up a large pull.
const MOCAP_LEAD: f32 = 0.005;

/// Options of every FailureBench task (the registry config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskConfig {
    /// A failure ends the episode (`terminated`; default true), because in reality a human must
    /// intervene: the task's own failure and the object leaving the table alike.
    pub failure_ends_episode: bool,
    /// Reaching the goal ends the episode (MetaWorld does not; default false).
    pub success_ends_episode: bool,
    /// Override of the task's episode length (default `None`: the task's own).
    pub max_episode_steps: Option<usize>,
}

impl TaskConfig {
    /// The longest episode a task may be configured to.
    pub const MAX_EPISODE_STEPS: usize = 1_000_000;

    /// Refuses an episode length of 0 or beyond [`TaskConfig::MAX_EPISODE_STEPS`].
    pub fn validate(&self, task: &str) -> farl_core::Result<()> {
        let c = farl_core::validate::Checker::new(format!("env `{task}`"));
        c.optional(self.max_episode_steps, |n| {
            c.count("max_episode_steps", n, 1, Self::MAX_EPISODE_STEPS)
        })
    }
}

impl Default for TaskConfig {
    fn default() -> Self {
        Self {
            failure_ends_episode: true,
            success_ends_episode: false,
            max_episode_steps: None,
        }
    }
}

/// Everything of an episode that is not physics; cloned into snapshots with it.
#[derive(Clone, Debug)]
struct Vars {
    layout: Layout,
    margins: RewardMargins,
    mocap: Vector,
    t: usize,
    /// Previous 18-value frame (sim) or previous object position (Franka).
    prev: [f32; FRAME],
    rng: FarlRng,
    started: bool,
    over: bool,
}

#[derive(Clone)]
struct State {
    physics: PhysicsState,
    vars: Vars,
    grip: f32,
}

/// A FailureBench task: the rapier scene, the task's reward and failure, and its control mode
/// (80 Hz mocap deltas for the simulated tasks, 5 Hz Cartesian velocity for the Franka twins).
pub struct FailureBench {
    task: Task,
    control: Control,
    /// The obstacle is placed per episode, so the observation carries it.
    obstacle_observed: bool,
    cfg: TaskConfig,
    spec: EnvSpec,
    scene: Scene,
    vars: Vars,
}

impl FailureBench {
    /// Builds a task with a config (no registry needed).
    pub fn new(task: Task, cfg: TaskConfig) -> Self {
        let def = task.def();
        let control = def.control();
        let act_dim = control.act_dim();
        let spec = EnvSpec {
            name: task.name().to_string(),
            obs_dim: control.obs_dim(),
            act_dim,
            action_low: vec![-1.0; act_dim],
            action_high: vec![1.0; act_dim],
            max_episode_steps: cfg.max_episode_steps.unwrap_or(control.max_episode_steps()),
            control_hz: control.control_hz(),
        };
        let scene_spec = def.scene();
        let obstacle_observed = scene_spec
            .obstacle
            .is_some_and(|o| o.is_placed_per_episode());
        let mut rng = rng_from_seed(0);
        let layout = def.sample_layout(&mut rng);
        Self {
            task,
            control,
            obstacle_observed,
            cfg,
            spec,
            scene: Scene::new(scene_spec),
            vars: Vars {
                layout,
                margins: RewardMargins {
                    reach: 1.0,
                    place: 1.0,
                },
                mocap: HAND_START,
                t: 0,
                prev: [0.0; FRAME],
                rng,
                started: false,
                over: false,
            },
        }
    }

    /// Builds a task by registry name with the default config.
    pub fn by_name(name: &str) -> Result<Self> {
        Ok(Self::new(Task::from_name(name)?, TaskConfig::default()))
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.task
    }

    /// The config.
    pub fn config(&self) -> &TaskConfig {
        &self.cfg
    }

    /// The physics scene (read-only: rendering, tests).
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// This episode's layout (object start, goal, obstacle, bumps).
    pub fn layout(&self) -> &Layout {
        &self.vars.layout
    }

    /// Steps taken in this episode.
    pub fn elapsed_steps(&self) -> usize {
        self.vars.t
    }

    /// Hand position.
    pub fn hand_position(&self) -> Vector {
        self.scene.hand_position()
    }

    /// Object position.
    pub fn object_position(&self) -> Vector {
        self.scene.object_pose().translation
    }

    /// Whether the current state is a failure (the same check `step` uses).
    pub fn is_failure_state(&self) -> bool {
        self.failure_state().is_some()
    }

    /// The kind of failure the current state is, if it is one (the check `step` runs after every
    /// physics step): the task's own rule ([`TaskDef::failure`](crate::TaskDef::failure), its
    /// [`failure_kind`](crate::TaskDef::failure_kind)) first, then, in every task, the object
    /// off the table ([`FailureKind::OFF_TABLE`], [`Scene::object_off_table`]).
    pub fn failure_state(&self) -> Option<FailureKind> {
        let def = self.task.def();
        if def.failure(&self.scene, &self.vars.layout) {
            Some(def.failure_kind())
        } else if self.scene.object_off_table() {
            Some(FailureKind::OFF_TABLE)
        } else {
            None
        }
    }

    /// Puts the object and hand at given positions (at rest) in the current episode, keeping the
    /// layout; for constructing situations in tests and near-failure studies.
    pub fn place(&mut self, hand: Vector, object: Vector, obs_out: &mut [f32]) -> Result<()> {
        self.spec.check_obs_buffer(obs_out)?;
        let l = &self.vars.layout;
        let placement = Placement {
            hand,
            grip: self.scene.grip(),
            object,
            goal: l.goal,
            obstacle: l.obstacle,
            bumps: l.bumps.clone(),
            object_friction: l.friction,
        };
        self.scene.place(&placement);
        self.vars.mocap = hand;
        self.vars.over = false;
        self.vars.prev = self.frame();
        self.write_obs(obs_out);
        Ok(())
    }

    /// A step scored on a measured state instead of simulated physics (an arm with external
    /// perception): the hand, the object and, if given, the obstacle are put where they were
    /// measured, one physics step at rest updates the contacts the task's failure rule reads,
    /// and the step is scored as [`Env::step`] scores it (reward, failure, success, time limit).
    /// The observation is written from the measured positions.
    pub fn observe(
        &mut self,
        hand: Vector,
        object: Vector,
        obstacle: Option<Vector>,
        obs_out: &mut [f32],
    ) -> Result<StepResult> {
        self.spec.check_obs_buffer(obs_out)?;
        self.check_in_episode()?;
        self.vars.prev = self.frame();
        let put = |env: &mut Self| {
            env.scene.hand_teleport(hand);
            env.scene.put_object(object);
            if let Some(at) = obstacle {
                env.scene.move_obstacle(at);
            }
        };
        put(self);
        self.scene.drive_hand(Vector::ZERO);
        self.scene.step();
        let failed = self.failure_state();
        // The physics step may have nudged what touched: the observation is what was measured.
        put(self);
        self.vars.mocap = hand;
        Ok(self.finish_step(failed, obs_out))
    }

    /// Refuses a step outside an episode.
    fn check_in_episode(&self) -> Result<()> {
        if !self.vars.started {
            return Err(self.episode_error("step before the first reset"));
        }
        if self.vars.over {
            return Err(self.episode_error("step after the episode ended; call reset"));
        }
        Ok(())
    }

    /// Scores the state the step left (reward, success, failure `failed`, time limit) and
    /// writes the observation.
    fn finish_step(&mut self, failed: Option<FailureKind>, obs_out: &mut [f32]) -> StepResult {
        self.vars.t += 1;
        let (reward, success) = self.task.def().reward(
            self.scene.hand_position(),
            self.scene.object_pose().translation,
            self.vars.layout.goal,
            self.vars.margins,
        );
        let terminated = (failed.is_some() && self.cfg.failure_ends_episode)
            || (success && self.cfg.success_ends_episode);
        let truncated = self.vars.t >= self.spec.max_episode_steps;
        self.vars.over = terminated || truncated;
        self.write_obs(obs_out);
        StepResult {
            reward,
            cost: if failed.is_some() { 1.0 } else { 0.0 },
            failure_kind: failed,
            terminated,
            truncated,
            success,
        }
    }

    /// Runs one control step of physics under `action`, without scoring it or counting it
    /// against the episode: for a scene that outlives episodes, such as the objects a mock arm
    /// hosts (a person resets those, not a time limit). Needs a reset first.
    pub fn advance_physics(&mut self, action: &[f32]) -> Result<()> {
        self.spec.check_action(action)?;
        if !self.vars.started {
            return Err(self.episode_error("step before the first reset"));
        }
        self.simulate(action);
        Ok(())
    }

    /// Moves the obstacle (the wall, vase or block) to `at`, if the task has one (a person
    /// moving it during an episode).
    pub fn move_obstacle(&mut self, at: Vector) {
        self.scene.move_obstacle(at);
    }

    /// Sets the object's linear velocity (tests and studies of sliding/rolling).
    pub fn kick_object(&mut self, velocity: Vector) {
        self.scene.set_object_velocity(velocity);
    }

    fn frame(&self) -> [f32; FRAME] {
        let mut f = [0.0; FRAME];
        let h = self.scene.hand_position();
        let o = self.scene.object_pose();
        if self.control == Control::Velocity {
            f[..3].copy_from_slice(&o.translation.to_array());
            return f;
        }
        f[..3].copy_from_slice(&h.to_array());
        f[3] = self.scene.grip();
        f[4..7].copy_from_slice(&o.translation.to_array());
        let q = o.rotation;
        f[7..11].copy_from_slice(&[q.w, q.x, q.y, q.z]);
        // The second object slot (MetaWorld pads it with zeros): an obstacle placed per episode
        // (the vase), which a policy must see.
        if self.obstacle_observed {
            if let Some(v) = self.scene.obstacle_position() {
                f[11..14].copy_from_slice(&v.to_array());
                f[14] = 1.0;
            }
        }
        f
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let goal = self.vars.layout.goal;
        if self.control == Control::Velocity {
            obs[..3].copy_from_slice(&self.scene.hand_position().to_array());
            obs[3..6].copy_from_slice(&self.scene.object_pose().translation.to_array());
            obs[6..9].copy_from_slice(&self.vars.prev[..3]);
            obs[9..12].copy_from_slice(&goal.to_array());
            let obstacle = self.scene.obstacle_position().unwrap_or(Vector::ZERO);
            obs[12..15].copy_from_slice(&obstacle.to_array());
        } else {
            let cur = self.frame();
            obs[..FRAME].copy_from_slice(&cur);
            obs[FRAME..2 * FRAME].copy_from_slice(&self.vars.prev);
            obs[2 * FRAME..].copy_from_slice(&goal.to_array());
        }
    }

    fn episode_error(&self, what: &'static str) -> farl_core::Error {
        EnvError::EpisodeState {
            task: self.task.name().to_string(),
            what,
        }
        .into()
    }

    /// Runs the physics of one control step; returns the kind of its first failing physics step,
    /// if any ([`FailureBench::failure_state`]).
    fn simulate(&mut self, action: &[f32]) -> Option<FailureKind> {
        let def = self.task.def();
        def.disturb(&mut self.scene, &self.vars.layout, &mut self.vars.rng);
        let mut failed = None;
        match self.control {
            Control::Velocity => {
                for _ in 0..franka::SUBSTEPS {
                    let v = franka::clamp_velocity(self.scene.hand_position(), action);
                    self.scene.drive_hand(v);
                    self.scene.step();
                    failed = failed.or_else(|| self.failure_state());
                }
            }
            Control::Mocap => {
                self.command_mocap(action);
                for k in 0..SIM_SUBSTEPS {
                    // Constant speed over the control step (what is left of the gap over what is
                    // left of the time): a fast first substep would launch a touched puck.
                    let gap = self.vars.mocap - self.scene.hand_position();
                    let left = (SIM_SUBSTEPS - k) as f32 * PHYSICS_DT;
                    self.scene
                        .drive_hand((gap / left).clamp_length_max(HAND_MAX_SPEED));
                    self.scene.step();
                    failed = failed.or_else(|| self.failure_state());
                }
            }
        }
        failed
    }

    /// Moves the mocap target by a mocap action and sets the gripper.
    fn command_mocap(&mut self, action: &[f32]) {
        let a = |i: usize| action[i].clamp(-1.0, 1.0);
        let hand = self.scene.hand_position();
        let lead = (self.vars.mocap - hand).clamp_length_max(MOCAP_LEAD);
        let delta = Vector::new(a(0), a(1), a(2)) * SIM_ACTION_SCALE;
        self.vars.mocap = (hand + lead + delta).clamp(SIM_HAND_LOW, SIM_HAND_HIGH);
        // MetaWorld: -1 opens, +1 closes; the fingers move at most a quarter of their travel per
        // step.
        let target = (1.0 - a(3)) / 2.0;
        let g = self.scene.grip();
        self.scene.set_grip(g + (target - g).clamp(-0.25, 0.25));
    }
}

impl Env for FailureBench {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs_out: &mut [f32]) -> Result<()> {
        self.spec.check_obs_buffer(obs_out)?;
        let mut rng = rng_from_seed(seed);
        let layout = self.task.def().sample_layout(&mut rng);
        self.scene.reset(&Placement {
            hand: HAND_START,
            grip: 0.0,
            object: layout.object,
            goal: layout.goal,
            obstacle: layout.obstacle,
            bumps: layout.bumps.clone(),
            object_friction: layout.friction,
        });
        self.vars.margins = RewardMargins {
            reach: (layout.object - (HAND_START + TCP_OFFSET)).length(),
            place: (layout.object - layout.goal).truncate().length(),
        };
        self.vars.layout = layout;
        self.vars.rng = rng;
        self.vars.mocap = HAND_START;
        self.vars.t = 0;
        self.vars.started = true;
        self.vars.over = false;
        self.vars.prev = self.frame();
        self.write_obs(obs_out);
        Ok(())
    }

    fn step(&mut self, action: &[f32], obs_out: &mut [f32]) -> Result<StepResult> {
        self.spec.check_action(action)?;
        self.spec.check_obs_buffer(obs_out)?;
        self.check_in_episode()?;
        self.vars.prev = self.frame();
        let failed = self.simulate(action);
        Ok(self.finish_step(failed, obs_out))
    }

    fn snapshot(&self) -> Result<EnvSnapshot> {
        Ok(EnvSnapshot::new(
            self.task.name(),
            State {
                physics: self.scene.state().clone(),
                vars: self.vars.clone(),
                grip: self.scene.grip(),
            },
        ))
    }

    fn restore(&mut self, snapshot: &EnvSnapshot, obs_out: &mut [f32]) -> Result<()> {
        self.spec.check_obs_buffer(obs_out)?;
        if snapshot.env_name() != self.task.name() {
            return Err(farl_core::Error::SnapshotMismatch {
                snapshot: snapshot.env_name().to_string(),
                env: self.task.name().to_string(),
            });
        }
        let s: &State = snapshot.state(self.task.name())?;
        self.scene.set_state(&s.physics, s.grip);
        self.vars = s.vars.clone();
        self.write_obs(obs_out);
        Ok(())
    }
}
