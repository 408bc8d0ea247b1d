//! [`StateEstimator`]: the world beyond the arm, as a `RobotEnv` sees it. It is told where the
//! hand went during each control period and answers with the task observation and the task's
//! score of the new state (reward, failure). A real implementation wraps a camera pipeline and the
//! task's reward/failure functions; [`TwinScene`] is the simulated one: a FailureBench Franka twin
//! whose hand is made to follow the measured arm, so objects react to the real trajectory.

use farl_core::{Env, EnvSpec, Result, StepResult};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// The task frame (where a task's coordinates live) relative to the robot base.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TaskFrame {
    /// Pose of the task frame in the robot base frame.
    pub base_from_task: Isometry3<f64>,
}

impl TaskFrame {
    /// FailureBench's table frame (x lateral, y away from the robot, z up) for a Panda mounted at
    /// the table edge: table y = 0.25 m is the base origin's x = 0 plane, table x = −base y.
    /// The twins' workspace (x ±0.3, y 0.4–1.0, z 0.05–0.3) then lies 0.15–0.75 m in front of
    /// the base, inside the Panda's reach.
    pub fn failurebench_table() -> Self {
        Self {
            base_from_task: Isometry3::from_parts(
                Translation3::new(-0.25, 0.0, 0.0),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -std::f64::consts::FRAC_PI_2),
            ),
        }
    }

    /// A task-frame point in the base frame.
    pub fn to_base(&self, p: &Vector3<f64>) -> Vector3<f64> {
        (self.base_from_task * nalgebra::Point3::from(*p)).coords
    }

    /// A base-frame point in the task frame.
    pub fn to_task(&self, p: &Vector3<f64>) -> Vector3<f64> {
        (self.base_from_task.inverse() * nalgebra::Point3::from(*p)).coords
    }

    /// A task-frame vector (velocity) in the base frame.
    pub fn vector_to_base(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.base_from_task.rotation * v
    }
}

/// Estimates the task state from the world (see the module docs).
pub trait StateEstimator: Send {
    /// The task's spec (observation/action sizes, control rate, episode length).
    fn spec(&self) -> &EnvSpec;
    /// Where the hand must be (task frame) when an episode starts.
    fn hand_start(&self) -> Vector3<f64>;
    /// Hand speed of a unit action, m/s (actions are task-frame velocities in [-1, 1]).
    fn speed_per_action(&self) -> f64;
    /// Hand workspace (task frame, lower and upper corner).
    fn workspace(&self) -> (Vector3<f64>, Vector3<f64>);
    /// Starts an episode (the scene has been reset); writes the first observation.
    fn reset(&mut self, seed: u64, hand: Vector3<f64>, obs_out: &mut [f32]) -> Result<()>;
    /// The hand moved to `hand` (task frame) over the last control period: updates the world,
    /// writes the observation and scores the step.
    fn update(&mut self, hand: Vector3<f64>, obs_out: &mut [f32]) -> Result<StepResult>;
    /// Whether the estimate is current enough to move the arm on, checked before each command
    /// (default: always; the `perception` estimator refuses stale poses).
    fn check_fresh(&mut self) -> Result<()> {
        Ok(())
    }
}

/// A FailureBench Franka twin (`franka-fragile-push-wall`, ...): what both estimators score.
pub(crate) fn franka_twin(task: &str) -> Result<farl_envs::FailureBench> {
    let task = farl_envs::Task::from_name(task)?;
    if !task.is_franka() {
        return Err(farl_core::Error::Config {
            context: "RobotEnv task".into(),
            message: format!(
                "`{}` is not a Franka twin (5 Hz Cartesian velocity); use franka-fragile-push-wall, \
                 franka-disturbed-push or franka-bounded-soccer",
                task.name()
            ),
        });
    }
    Ok(farl_envs::FailureBench::new(
        task,
        farl_envs::TaskConfig::default(),
    ))
}

/// A task-frame point as FailureBench's vector.
pub(crate) fn scene_vector(p: Vector3<f64>) -> farl_envs::Vector {
    farl_envs::Vector::new(p.x as f32, p.y as f32, p.z as f32)
}

pub(crate) fn from_scene(v: farl_envs::Vector) -> Vector3<f64> {
    Vector3::new(v.x as f64, v.y as f64, v.z as f64)
}

/// The action that makes a twin's hand cover the way to `hand` (task frame) in one control
/// period: how a simulated scene follows a measured arm.
pub(crate) fn follow_action(env: &farl_envs::FailureBench, hand: Vector3<f64>, action: &mut [f32]) {
    let period = 1.0 / env.spec().control_hz as f64;
    let speed = TwinGeometry.speed_per_action();
    let gap = (hand - from_scene(env.hand_position())) / (speed * period);
    for (a, g) in action.iter_mut().zip(gap.iter()) {
        *a = g.clamp(-1.0, 1.0) as f32;
    }
}

/// Where the Franka twins' hand starts and may go, and its speed.
pub(crate) struct TwinGeometry;

impl TwinGeometry {
    pub(crate) fn hand_start(&self) -> Vector3<f64> {
        from_scene(farl_envs::tasks::HAND_START)
    }

    pub(crate) fn speed_per_action(&self) -> f64 {
        farl_envs::franka::MAX_SPEED as f64
    }

    pub(crate) fn workspace(&self) -> (Vector3<f64>, Vector3<f64>) {
        (
            from_scene(farl_envs::franka::WORKSPACE_LOW),
            from_scene(farl_envs::franka::WORKSPACE_HIGH),
        )
    }
}

/// The simulated estimator: a FailureBench Franka twin whose hand follows the measured arm.
pub struct TwinScene {
    env: farl_envs::FailureBench,
    action: Vec<f32>,
}

impl TwinScene {
    /// The twin of a FailureBench Franka task (`franka-fragile-push-wall`, ...).
    pub fn new(task: &str) -> Result<Self> {
        let env = franka_twin(task)?;
        let act_dim = env.spec().act_dim;
        Ok(Self {
            env,
            action: vec![0.0; act_dim],
        })
    }
}

impl StateEstimator for TwinScene {
    fn spec(&self) -> &EnvSpec {
        self.env.spec()
    }

    fn hand_start(&self) -> Vector3<f64> {
        TwinGeometry.hand_start()
    }

    fn speed_per_action(&self) -> f64 {
        TwinGeometry.speed_per_action()
    }

    fn workspace(&self) -> (Vector3<f64>, Vector3<f64>) {
        TwinGeometry.workspace()
    }

    fn reset(&mut self, seed: u64, _hand: Vector3<f64>, obs_out: &mut [f32]) -> Result<()> {
        // The scene starts with its hand at hand_start(), where RobotEnv has just homed the arm.
        self.env.reset(seed, obs_out)
    }

    fn update(&mut self, hand: Vector3<f64>, obs_out: &mut [f32]) -> Result<StepResult> {
        follow_action(&self.env, hand, &mut self.action);
        self.env.step(&self.action, obs_out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_frame_maps_the_twin_workspace_in_front_of_the_base() {
        let f = TaskFrame::failurebench_table();
        let start = f.to_base(&Vector3::new(0.0, 0.6, 0.2));
        assert!(
            (start - Vector3::new(0.35, 0.0, 0.2)).norm() < 1e-12,
            "{start}"
        );
        // Table +x is the robot's right (−y); table +y is away from the robot (+x).
        assert!((f.vector_to_base(&Vector3::x()) - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        assert!((f.vector_to_base(&Vector3::y()) - Vector3::x()).norm() < 1e-12);
        let p = Vector3::new(0.123, 0.789, 0.05);
        assert!((f.to_task(&f.to_base(&p)) - p).norm() < 1e-12);
    }
}
