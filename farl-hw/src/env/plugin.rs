//! The `robot` env plugin: a [`RobotEnv`] built from a config section, so an experiment runs on
//! an arm by naming it in `[env]`:
//!
//! ```toml
//! task = "franka-fragile-push-wall"
//!
//! [env]
//! name = "robot"
//! task = "franka-fragile-push-wall"          # the Franka twin it scores
//! robot = { name = "franka", addr = "172.16.0.2:1337" }
//! estimator = "twin"                          # default; "perception": poses from a detector
//! operator = "terminal"                       # a person resets the scene after a failure
//! perception = { listen = "0.0.0.0:5005" }    # the perception estimator's options
//! ```

use farl_core::registry::{build_robot, BuildContext};
use farl_core::{Env, Error, PluginRef, Result};
use serde::{Deserialize, Serialize};

use super::{AutoOperator, Operator, RobotEnv, RobotEnvConfig, StateEstimator, TaskFrame};
use super::{MockSceneOperator, PerceivedScene, PerceptionConfig, TerminalOperator, TwinScene};

/// Registry name of the robot env.
pub const ROBOT_ENV: &str = "robot";

/// State estimators the `robot` env knows.
pub const ESTIMATORS: &[&str] = &["twin", "perception"];

/// Operators the `robot` env knows.
pub const OPERATORS: &[&str] = &["auto", "terminal", "mock-scene"];

/// Options of the `robot` env.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotEnvPluginConfig {
    /// The Franka-twin task the env scores: its observation, reward and failure rule.
    pub task: String,
    /// The arm: a robot plugin (`franka`, `sim-panda`, ...) and its options.
    pub robot: PluginRef,
    /// How the task state is estimated: `twin` (the default), the task's simulated scene with
    /// its hand following the measured arm; or `perception`, object poses from another process
    /// (see [`super::perception`]).
    #[serde(default = "default_estimator")]
    pub estimator: String,
    /// Options of the `perception` estimator (default [`PerceptionConfig::default`]).
    #[serde(default)]
    pub perception: PerceptionConfig,
    /// Who resets the scene after a failure: `auto` (the default; nothing to reset in a
    /// simulated scene), `terminal` (a person, who presses Enter when done) or `mock-scene`
    /// (the objects of `farl robot mock-franka --scene`, reset at `scene_control`).
    #[serde(default = "default_operator")]
    pub operator: String,
    /// Where the `mock-scene` operator sends its reset requests (the mock prints it).
    #[serde(default)]
    pub scene_control: Option<String>,
}

fn default_estimator() -> String {
    "twin".into()
}

fn default_operator() -> String {
    "auto".into()
}

fn unknown(what: &str, name: &str, known: &[&str]) -> Error {
    Error::Config {
        context: format!("env `{ROBOT_ENV}`"),
        message: format!("unknown {what} `{name}`; known: {}", known.join(", ")),
    }
}

/// The estimator named `name` for `task` (`perception`: with options `perception`).
pub fn build_estimator(
    name: &str,
    task: &str,
    perception: &PerceptionConfig,
) -> Result<Box<dyn StateEstimator>> {
    match name {
        "twin" => Ok(Box::new(TwinScene::new(task)?)),
        "perception" => Ok(Box::new(PerceivedScene::new(task, perception)?)),
        other => Err(unknown("estimator", other, ESTIMATORS)),
    }
}

/// The operator named `name` (`mock-scene`: the mock's scene at `scene_control`).
pub fn build_operator(name: &str, scene_control: Option<&str>) -> Result<Box<dyn Operator>> {
    match name {
        "auto" => Ok(Box::new(AutoOperator)),
        "terminal" => Ok(Box::new(TerminalOperator)),
        "mock-scene" => {
            let addr = scene_control.ok_or_else(|| Error::Config {
                context: "operator `mock-scene`".into(),
                message:
                    "needs `scene_control`, the address `farl robot mock-franka --scene` prints"
                        .into(),
            })?;
            Ok(Box::new(MockSceneOperator::new(addr)?))
        }
        other => Err(unknown("operator", other, OPERATORS)),
    }
}

/// The `RobotEnv` a `robot` env section describes (connected), `seed` for the robot plugin.
pub fn build_robot_env(cfg: &RobotEnvPluginConfig, seed: u64) -> Result<RobotEnv> {
    // Every name is checked before the arm is connected.
    let estimator = build_estimator(&cfg.estimator, &cfg.task, &cfg.perception)?;
    let operator = build_operator(&cfg.operator, cfg.scene_control.as_deref())?;
    let robot = build_robot(
        &cfg.robot.name,
        &cfg.robot.config,
        &BuildContext::with_seed(seed),
    )?;
    RobotEnv::new(
        robot,
        estimator,
        operator,
        TaskFrame::failurebench_table(),
        RobotEnvConfig::default(),
    )
}

fn build(cfg: RobotEnvPluginConfig, ctx: &BuildContext) -> Result<Box<dyn Env>> {
    Ok(Box::new(build_robot_env(&cfg, ctx.seed)?))
}

farl_core::register_env!(
    ROBOT_ENV,
    "a robot arm (robot plugin) + state estimator scoring a Franka-twin task at its rate; one at a time",
    RobotEnvPluginConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;
    use farl_core::registry::build_env;

    fn section(text: &str) -> toml::Table {
        toml::from_str(text).unwrap()
    }

    #[test]
    fn the_robot_env_builds_on_a_simulated_panda_and_names_what_is_wrong() {
        let env = build_env(
            ROBOT_ENV,
            &section("task = \"franka-fragile-push-wall\"\nrobot = { name = \"sim-panda\" }"),
            &BuildContext::default(),
        )
        .unwrap();
        assert_eq!(env.spec().name, "franka-fragile-push-wall");
        assert_eq!(env.max_parallel(), Some(1));
        for (text, wanted) in [
            ("task = \"bounded-push\"\nrobot = { name = \"sim-panda\" }", "not a Franka twin"),
            ("task = \"franka-fragile-push-wall\"\nrobot = { name = \"no-arm\" }", "no-arm"),
            (
                "task = \"franka-fragile-push-wall\"\nrobot = { name = \"sim-panda\" }\noperator = \"butler\"",
                "unknown operator `butler`; known: auto, terminal",
            ),
            (
                "task = \"franka-fragile-push-wall\"\nrobot = { name = \"sim-panda\" }\nestimator = \"camera\"",
                "unknown estimator `camera`",
            ),
            ("task = \"franka-fragile-push-wall\"", "robot"),
        ] {
            let err = build_env(ROBOT_ENV, &section(text), &BuildContext::default())
                .err()
                .unwrap()
                .to_string();
            assert!(err.contains(wanted), "{text}: {err}");
        }
    }
}
