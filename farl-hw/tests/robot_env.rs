//! RobotEnv: the Franka-twin task through a robot, on sim-panda and on the mock Franka.

use farl_core::{ActMode, Env};
use farl_hw::env::{AutoOperator, RobotEnv, RobotEnvConfig, TaskFrame, TwinScene};
use farl_hw::franka::{Franka, FrankaConfig};
use farl_hw::mock::{Faults, MockConfig, MockFranka, MockMode};
use farl_hw::sim_panda::{SimPanda, SimPandaConfig};

struct Episode {
    ret: f32,
    steps: usize,
    failure: bool,
    success: bool,
}

fn run_episode(env: &mut RobotEnv, seed: u64) -> Episode {
    let task = farl_envs::Task::from_name("franka-fragile-push-wall").unwrap();
    let policy = farl_envs::scripted::expert(task);
    let mut rng = farl_core::rng::rng_from_seed(seed);
    let mut obs = vec![0.0; env.spec().obs_dim];
    let mut act = vec![0.0; env.spec().act_dim];
    env.reset(seed, &mut obs).unwrap();
    let mut ep = Episode { ret: 0.0, steps: 0, failure: false, success: false };
    loop {
        policy.act(&obs, ActMode::Mean, &mut rng, &mut act).unwrap();
        let r = env.step(&act, &mut obs).unwrap();
        ep.ret += r.reward;
        ep.steps += 1;
        ep.failure |= r.is_failure();
        ep.success = r.success;
        if r.done() {
            return ep;
        }
    }
}

/// The same expert in the pure simulation, for comparison.
fn sim_return(seed: u64) -> f32 {
    let task = farl_envs::Task::from_name("franka-fragile-push-wall").unwrap();
    let mut env = farl_envs::FailureBench::new(task, farl_envs::TaskConfig::default());
    let policy = farl_envs::scripted::expert(task);
    let mut rng = farl_core::rng::rng_from_seed(seed);
    let mut obs = vec![0.0; env.spec().obs_dim];
    let mut act = vec![0.0; env.spec().act_dim];
    env.reset(seed, &mut obs).unwrap();
    let mut ret = 0.0;
    loop {
        policy.act(&obs, ActMode::Mean, &mut rng, &mut act).unwrap();
        let r = env.step(&act, &mut obs).unwrap();
        ret += r.reward;
        if r.done() {
            return ret;
        }
    }
}

#[test]
fn expert_on_sim_panda_is_deterministic_and_close_to_the_simulation() {
    let make = || {
        RobotEnv::new(
            Box::new(SimPanda::new(&SimPandaConfig::default())),
            Box::new(TwinScene::new("franka-fragile-push-wall").unwrap()),
            Box::new(AutoOperator),
            TaskFrame::failurebench_table(),
            RobotEnvConfig::default(),
        )
        .unwrap()
    };
    let mut env = make();
    let a = run_episode(&mut env, 3);
    let b = run_episode(&mut make(), 3);
    assert_eq!((a.ret, a.steps), (b.ret, b.steps), "same seed, same episode");
    let sim = sim_return(3);
    assert!(a.steps > 10, "{} steps", a.steps);
    // The arm lags the ideal hand by the filter and the rate limiter, so returns differ a little.
    assert!((a.ret - sim).abs() < 0.25 * sim.abs().max(1.0), "robot {} vs sim {sim}", a.ret);
    assert!(!a.failure, "expert failed on sim-panda");
    let _second = run_episode(&mut env, 4);
    assert_eq!(env.episodes(), 2);
    assert_eq!(env.interventions(), 0);
}

#[test]
fn expert_against_the_mock_franka_in_lockstep() {
    let mock = MockFranka::start(MockConfig { mode: MockMode::Lockstep, faults: Faults::default(), ..MockConfig::default() })
        .unwrap();
    let robot = Franka::new(FrankaConfig { addr: mock.addr().to_string(), ..FrankaConfig::default() });
    let mut env = RobotEnv::new(
        Box::new(robot),
        Box::new(TwinScene::new("franka-fragile-push-wall").unwrap()),
        Box::new(AutoOperator),
        TaskFrame::failurebench_table(),
        RobotEnvConfig::default(),
    )
    .unwrap();
    let ep = run_episode(&mut env, 3);
    env.close().unwrap();
    let s = mock.stats();
    assert!(ep.steps > 10 && !ep.failure, "{} steps, failure {}", ep.steps, ep.failure);
    assert!(s.reflexes.is_empty() && s.stale_id_commands == 0, "{s:?}");
    assert!(s.commands_applied as usize > ep.steps * 150, "{s:?}");
    let _ = ep.success;
}
