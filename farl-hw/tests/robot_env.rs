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
    let mut ep = Episode {
        ret: 0.0,
        steps: 0,
        failure: false,
        success: false,
    };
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
    assert_eq!(
        (a.ret, a.steps),
        (b.ret, b.steps),
        "same seed, same episode"
    );
    let sim = sim_return(3);
    assert!(a.steps > 10, "{} steps", a.steps);
    // The arm lags the ideal hand by the filter and the rate limiter, so returns differ a little.
    assert!(
        (a.ret - sim).abs() < 0.25 * sim.abs().max(1.0),
        "robot {} vs sim {sim}",
        a.ret
    );
    assert!(!a.failure, "expert failed on sim-panda");
    let _second = run_episode(&mut env, 4);
    assert_eq!(env.episodes(), 2);
    assert_eq!(env.interventions(), 0);
}

#[test]
fn expert_against_the_mock_franka_in_lockstep() {
    let mock = MockFranka::start(MockConfig {
        mode: MockMode::Lockstep,
        faults: Faults::default(),
        ..MockConfig::default()
    })
    .unwrap();
    let robot = Franka::new(FrankaConfig {
        addr: mock.addr().to_string(),
        ..FrankaConfig::default()
    });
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
    assert!(
        ep.steps > 10 && !ep.failure,
        "{} steps, failure {}",
        ep.steps,
        ep.failure
    );
    assert!(s.reflexes.is_empty() && s.stale_id_commands == 0, "{s:?}");
    assert!(s.commands_applied as usize > ep.steps * 150, "{s:?}");
    let _ = ep.success;
}

/// Counts the scene resets it is asked for.
struct CountingOperator(std::sync::Arc<std::sync::atomic::AtomicUsize>);

impl farl_hw::env::Operator for CountingOperator {
    fn reset_scene(&mut self, _episode: usize, reason: &str) -> farl_core::Result<()> {
        assert!(
            reason == "constraint violated (wall_contact)"
                || reason == "constraint violated (off_table)",
            "{reason}"
        );
        self.0.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Ok(())
    }
}

#[test]
fn a_failure_calls_the_operator_and_counts_an_intervention() {
    let calls = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let mut env = RobotEnv::new(
        Box::new(SimPanda::new(&SimPandaConfig::default())),
        Box::new(TwinScene::new("franka-fragile-push-wall").unwrap()),
        Box::new(CountingOperator(calls.clone())),
        TaskFrame::failurebench_table(),
        RobotEnvConfig::default(),
    )
    .unwrap();
    let mut obs = vec![0.0; env.spec().obs_dim];
    // Behind the puck, then push it straight at the wall's centre.
    env.reset(0, &mut obs).unwrap();
    let puck = [obs[3], obs[4]];
    let wall = farl_envs::tasks::WALL_CENTER;
    let (dx, dy) = (wall[0] - puck[0], wall[1] - puck[1]);
    let n = (dx * dx + dy * dy).sqrt();
    let dir = [dx / n, dy / n];
    let behind = [puck[0] - 0.07 * dir[0], puck[1] - 0.07 * dir[1], 0.05];
    let mut failed = false;
    let mut pushing = false;
    for _ in 0..100 {
        let hand = [obs[0], obs[1], obs[2]];
        let err = [
            behind[0] - hand[0],
            behind[1] - hand[1],
            behind[2] - hand[2],
        ];
        pushing |= err.iter().map(|e| e * e).sum::<f32>().sqrt() < 0.01;
        let act = if pushing {
            [dir[0], dir[1], -0.2]
        } else {
            [
                (err[0] * 8.0).clamp(-1.0, 1.0),
                (err[1] * 8.0).clamp(-1.0, 1.0),
                (err[2] * 8.0).clamp(-1.0, 1.0),
            ]
        };
        let r = env.step(&act, &mut obs).unwrap();
        if r.is_failure() {
            assert!(r.terminated, "a failure ends the episode");
            failed = true;
            break;
        }
    }
    assert!(failed, "pushing the puck into the wall is a failure");
    assert_eq!(env.interventions(), 0, "counted when the scene is reset");
    env.reset(1, &mut obs).unwrap();
    assert_eq!(
        (
            env.interventions(),
            calls.load(std::sync::atomic::Ordering::SeqCst)
        ),
        (1, 1)
    );
    // Stepping a finished episode is refused; NaN actions never reach the robot.
    assert!(env.step(&[f32::NAN, 0.0, 0.0], &mut obs).is_err());
}
