//! A task defined and registered outside farl-envs (in this test crate) is a FailureBench task
//! like the built-in ones: found by name, built by the env registry, solved by the scripted
//! expert, collected into demos, rendered.

use farl_core::registry::{self, BuildContext, EnvPlugin};
use farl_envs::scene::{Scene, SceneSpec};
use farl_envs::tasks::{object_and_goal, Layout, Rect, PUCK, PUCK_FRICTION};
use farl_envs::{demos, reference, rollout, scripted, EnvError, FailureBench, Task, TaskDef};

/// Push a puck up a lane 12 cm wide; failure = the puck leaves the lane.
struct LanePush;

const LANE: Rect = Rect {
    x: (-0.06, 0.06),
    y: (0.55, 0.95),
};

impl TaskDef for LanePush {
    fn scene(&self) -> SceneSpec {
        SceneSpec::new(PUCK, PUCK_FRICTION)
    }
    fn sample_layout(&self, rng: &mut dyn rand::RngCore) -> Layout {
        let (object, goal) = object_and_goal(
            rng,
            (-0.02, 0.02),
            (0.6, 0.65),
            (-0.02, 0.02),
            (0.85, 0.9),
            0.02,
        );
        Layout::new(object, goal, PUCK_FRICTION)
    }
    fn failure(&self, scene: &Scene, _layout: &Layout) -> bool {
        let p = scene.object_pose().translation;
        !LANE.contains(p.x, p.y)
    }
    fn boundary(&self) -> Option<Rect> {
        Some(LANE)
    }
}

const LANE_PUSH: Task = Task::new(
    "test-lane-push",
    "test: push a puck up a lane; failure = it leaves the lane",
    &LanePush,
);
farl_envs::register_task!(LANE_PUSH);

/// Registered twice under one name: lookups say so instead of picking one.
const TWICE: Task = Task::new("test-twice", "registered twice", &LanePush);
farl_envs::register_task!(TWICE);
farl_envs::register_task!(TWICE);

#[test]
fn a_task_registered_downstream_is_built_by_name() {
    assert_eq!(Task::from_name("test-lane-push").unwrap(), LANE_PUSH);
    assert!(Task::registered().contains(&LANE_PUSH));
    assert!(registry::names::<EnvPlugin>().contains(&"test-lane-push".to_string()));
    let cfg: toml::Table = toml::from_str("max_episode_steps = 50").unwrap();
    let mut env = registry::build_env("test-lane-push", &cfg, &BuildContext::default()).unwrap();
    let spec = env.spec().clone();
    assert_eq!(spec.name, "test-lane-push");
    assert_eq!(
        (spec.obs_dim, spec.act_dim, spec.max_episode_steps),
        (39, 4, 50)
    );
    let expert = scripted::by_name(LANE_PUSH, "expert").unwrap();
    let s = rollout::evaluate(env.as_mut(), expert.as_ref(), 0.0, 2, 0).unwrap();
    assert_eq!((s.episodes, s.failure_episodes), (2, 0));
    assert_eq!(s.mean_length, 50.0, "{s:?}");
}

#[test]
fn the_scripted_expert_solves_it_and_its_demos_collect() {
    let mut env = FailureBench::by_name("test-lane-push").unwrap();
    let expert = scripted::expert(LANE_PUSH);
    let s = rollout::evaluate(&mut env, expert.as_ref(), 0.0, 4, 1).unwrap();
    assert_eq!(s.failure_episodes, 0, "{s:?}");
    assert!(s.success_rate >= 0.75, "{s:?}");
    let r = reference::try_expert_reference_return(LANE_PUSH).unwrap();
    assert!(r > 0.0);
    let cfg = demos::DemoConfig::for_task(LANE_PUSH);
    let data = demos::collect_task_demos(LANE_PUSH, 2, 0, &cfg).unwrap();
    assert_eq!(data.episodes().len(), 2);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("lane.png");
    let trace = farl_envs::render::trace_episode(LANE_PUSH, expert.as_ref(), 0.0, 3).unwrap();
    farl_envs::render::draw(LANE_PUSH, &trace, &out).unwrap();
    assert!(out.exists());
}

#[test]
fn a_name_registered_twice_is_an_error_not_a_pick() {
    let err = Task::from_name("test-twice").unwrap_err();
    assert!(matches!(err, EnvError::DuplicateTask(_)), "{err}");
    let err = registry::build_env("test-twice", &toml::Table::new(), &BuildContext::default())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("more than once"), "{err}");
    let err = Task::from_name("test-lane-pus").unwrap_err().to_string();
    assert!(
        err.contains("test-lane-push") && err.contains("bounded-push"),
        "{err}"
    );
}
