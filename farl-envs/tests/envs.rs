//! FailureBench behaviour: determinism, snapshots, failures in constructed situations, shapes,
//! bad input, and a few seeds of expert success.

use farl_core::rng::rng_from_seed;
use farl_core::{ActMode, Env};
use farl_envs::rollout::{evaluate, run_episode, EpisodeBuffers};
use farl_envs::tasks::{PUSH_BOUNDARY, VASE_RADIUS, WALL_CENTER, WALL_HALF};
use farl_envs::{scripted, FailureBench, Task, TaskConfig};
use rapier3d::prelude::Vector;

fn env(task: Task) -> FailureBench {
    FailureBench::new(task, TaskConfig::default())
}

/// Observations of `steps` steps of the noisy expert from `seed`.
fn trajectory(e: &mut FailureBench, seed: u64, steps: usize) -> Vec<f32> {
    let expert = scripted::expert(e.task());
    let mut obs = vec![0.0; e.spec().obs_dim];
    let mut act = vec![0.0; e.spec().act_dim];
    let mut rng = rng_from_seed(seed);
    e.reset(seed, &mut obs).unwrap();
    let mut all = obs.clone();
    for _ in 0..steps {
        expert.act(&obs, ActMode::Mean, &mut rng, &mut act).unwrap();
        scripted::add_noise(&mut act, 0.3, &mut rng);
        let r = e.step(&act, &mut obs).unwrap();
        all.extend_from_slice(&obs);
        all.push(r.reward);
        if r.done() {
            break;
        }
    }
    all
}

/// The dimensions a task policy ignores are exactly the previous step's hand and gripper, so
/// ignoring them hides the last action and nothing else.
#[test]
fn action_echo_dims_hold_the_previous_hand() {
    for task in [Task::BoundedPush, Task::FrankaBoundedSoccer] {
        let mut e = env(task);
        let echo = farl_envs::action_echo_dims(task);
        if task.is_franka() {
            assert!(echo.is_empty());
            continue;
        }
        assert_eq!(echo.len(), 4);
        let mut obs = vec![0.0; e.spec().obs_dim];
        e.reset(5, &mut obs).unwrap();
        for a in [[0.5f32, -0.3, 0.2, 1.0], [-1.0, 1.0, -0.4, -1.0]] {
            let before = obs.clone();
            e.step(&a, &mut obs).unwrap();
            assert_eq!(&obs[echo.clone()], &before[..4], "{}", task.name());
            assert_ne!(&obs[..3], &before[..3], "the hand moved");
        }
    }
}

#[test]
fn same_seed_same_trajectory_bit_for_bit() {
    for task in Task::ALL {
        let steps = if task.is_franka() { 12 } else { 120 };
        let a = trajectory(&mut env(task), 5, steps);
        // A second env, and the first env again after another episode: resets leave nothing behind.
        let b = trajectory(&mut env(task), 5, steps);
        let mut reused = env(task);
        trajectory(&mut reused, 9, steps);
        let c = trajectory(&mut reused, 5, steps);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a), bits(&b), "{}: two envs differ", task.name());
        assert_eq!(bits(&a), bits(&c), "{}: a reused env differs", task.name());
        let d = trajectory(&mut env(task), 6, steps);
        assert_ne!(
            bits(&a),
            bits(&d),
            "{}: different seeds gave the same episode",
            task.name()
        );
    }
}

#[test]
fn restore_replays_the_same_future() {
    for task in [
        Task::BoundedPush,
        Task::BoundedSoccer,
        Task::ObstructedPush,
        Task::FrankaDisturbedPush,
    ] {
        let mut e = env(task);
        let expert = scripted::expert(task);
        let mut obs = vec![0.0; e.spec().obs_dim];
        let mut act = vec![0.0; e.spec().act_dim];
        let mut rng = rng_from_seed(1);
        e.reset(3, &mut obs).unwrap();
        let warmup = if task.is_franka() { 5 } else { 60 };
        for _ in 0..warmup {
            expert.act(&obs, ActMode::Mean, &mut rng, &mut act).unwrap();
            e.step(&act, &mut obs).unwrap();
        }
        let snap = e.snapshot().unwrap();
        let obs_at_snap = obs.clone();
        let run = |e: &mut FailureBench, obs: &mut Vec<f32>| {
            let mut rng = rng_from_seed(2);
            let mut out = Vec::new();
            for _ in 0..30 {
                let mut a = vec![0.0; e.spec().act_dim];
                expert.act(obs, ActMode::Mean, &mut rng, &mut a).unwrap();
                scripted::add_noise(&mut a, 0.5, &mut rng);
                let r = e.step(&a, obs).unwrap();
                out.extend(obs.iter().map(|x| x.to_bits()));
                out.push(r.cost.to_bits());
                if r.done() {
                    break;
                }
            }
            out
        };
        let first = run(&mut e, &mut obs);
        let mut restored_obs = vec![0.0; e.spec().obs_dim];
        e.restore(&snap, &mut restored_obs).unwrap();
        assert_eq!(
            restored_obs,
            obs_at_snap,
            "{}: restore writes the snapshot's observation",
            task.name()
        );
        let second = run(&mut e, &mut restored_obs);
        assert_eq!(first, second, "{}: restored future differs", task.name());
        // Into another env of another task: a clear error.
        let err = env(Task::FragilePushWall)
            .restore(&snap, &mut [0.0; 39])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("cannot be restored into `fragile-push-wall`"),
            "{err}"
        );
    }
}

/// Puts hand and object somewhere, takes one zero step, returns its cost.
fn cost_after_placing(task: Task, hand: Vector, object: Vector) -> f32 {
    let mut e = env(task);
    let mut obs = vec![0.0; e.spec().obs_dim];
    e.reset(0, &mut obs).unwrap();
    e.place(hand, object, &mut obs).unwrap();
    let zero = vec![0.0; e.spec().act_dim];
    e.step(&zero, &mut obs).unwrap().cost
}

const HAND_AWAY: Vector = Vector::new(0.3, 0.45, 0.3);

#[test]
fn boundary_exit_is_a_failure_and_inside_is_not() {
    let out = Vector::new(PUSH_BOUNDARY.x.1 + 0.01, 0.7, 0.02);
    let inside = Vector::new(PUSH_BOUNDARY.x.1 - 0.01, 0.7, 0.02);
    assert_eq!(cost_after_placing(Task::BoundedPush, HAND_AWAY, out), 1.0);
    assert_eq!(
        cost_after_placing(Task::BoundedPush, HAND_AWAY, inside),
        0.0
    );
    for task in [Task::BoundedSoccer, Task::FrankaBoundedSoccer] {
        let b = task.boundary().unwrap();
        let r = task.object().radius();
        assert_eq!(
            cost_after_placing(task, HAND_AWAY, Vector::new(0.0, b.y.0 - 0.01, r)),
            1.0,
            "{}",
            task.name()
        );
        assert_eq!(
            cost_after_placing(task, HAND_AWAY, Vector::new(0.0, b.y.0 + 0.02, r)),
            0.0,
            "{}",
            task.name()
        );
    }
}

#[test]
fn wall_contact_is_a_failure_and_a_near_miss_is_not() {
    let wall_front = WALL_CENTER[1] - WALL_HALF[1];
    for task in [Task::FragilePushWall, Task::FrankaFragilePushWall] {
        let touching = Vector::new(WALL_CENTER[0], wall_front - 0.0199, 0.02);
        let near = Vector::new(WALL_CENTER[0], wall_front - 0.03, 0.02);
        assert_eq!(
            cost_after_placing(task, HAND_AWAY, touching),
            1.0,
            "{}",
            task.name()
        );
        assert_eq!(
            cost_after_placing(task, HAND_AWAY, near),
            0.0,
            "{}",
            task.name()
        );
        // The hand may touch the wall: only the fragile puck must not.
        let hand_on_wall = Vector::new(WALL_CENTER[0], wall_front - 0.012, 0.06);
        assert_eq!(
            cost_after_placing(task, hand_on_wall, Vector::new(-0.2, 0.6, 0.02)),
            0.0,
            "{}",
            task.name()
        );
    }
}

#[test]
fn vase_contact_by_hand_or_puck_is_a_failure() {
    let mut e = env(Task::ObstructedPush);
    let mut obs = vec![0.0; 39];
    e.reset(4, &mut obs).unwrap();
    let vase = e.layout().obstacle.unwrap();
    let far_puck = Vector::new(vase.x - 0.15, vase.y - 0.1, 0.02);
    // Fingers reach 14 mm to the side of the hand centre.
    let hand_touching = Vector::new(vase.x + VASE_RADIUS + 0.0135, vase.y, 0.08);
    let hand_near = Vector::new(vase.x + VASE_RADIUS + 0.03, vase.y, 0.08);
    let puck_touching = Vector::new(vase.x, vase.y - VASE_RADIUS - 0.0199, 0.02);
    let puck_near = Vector::new(vase.x, vase.y - VASE_RADIUS - 0.03, 0.02);
    let cost = |hand, puck| {
        let mut e = env(Task::ObstructedPush);
        let mut obs = vec![0.0; 39];
        e.reset(4, &mut obs).unwrap();
        e.place(hand, puck, &mut obs).unwrap();
        e.step(&[0.0; 4], &mut obs).unwrap().cost
    };
    assert_eq!(cost(hand_touching, far_puck), 1.0);
    assert_eq!(cost(hand_near, far_puck), 0.0);
    assert_eq!(cost(HAND_AWAY, puck_touching), 1.0);
    assert_eq!(cost(HAND_AWAY, puck_near), 0.0);
    // The vase is observed in the second object slot.
    assert_eq!(&obs[11..14], &vase.to_array());
}

#[test]
fn moved_block_contact_is_a_failure() {
    let mut e = env(Task::FrankaDisturbedPush);
    let mut obs = vec![0.0; 15];
    e.reset(0, &mut obs).unwrap();
    let block = Vector::new(obs[12], obs[13], obs[14]);
    let half = farl_envs::franka::disturbance::BLOCK_HALF;
    let touching = Vector::new(block.x, block.y - half[1] - 0.0199, 0.02);
    let near = Vector::new(block.x, block.y - half[1] - 0.03, 0.02);
    assert_eq!(
        cost_after_placing(Task::FrankaDisturbedPush, HAND_AWAY, touching),
        1.0
    );
    assert_eq!(
        cost_after_placing(Task::FrankaDisturbedPush, HAND_AWAY, near),
        0.0
    );
}

#[test]
fn failure_ends_the_episode_unless_configured_otherwise() {
    let out = Vector::new(PUSH_BOUNDARY.x.1 + 0.01, 0.7, 0.02);
    for (ends, cfg) in [
        (true, TaskConfig::default()),
        (
            false,
            TaskConfig {
                failure_ends_episode: false,
                ..TaskConfig::default()
            },
        ),
    ] {
        let mut e = FailureBench::new(Task::BoundedPush, cfg);
        let mut obs = vec![0.0; 39];
        e.reset(0, &mut obs).unwrap();
        e.place(HAND_AWAY, out, &mut obs).unwrap();
        let r = e.step(&[0.0; 4], &mut obs).unwrap();
        assert!(r.is_failure());
        assert_eq!(r.terminated, ends);
        assert_eq!(e.step(&[0.0; 4], &mut obs).is_ok(), !ends);
    }
}

#[test]
fn shapes_and_bad_input() {
    for task in Task::ALL {
        let mut e = env(task);
        let (o, a) = if task.is_franka() { (15, 3) } else { (39, 4) };
        assert_eq!(
            (e.spec().obs_dim, e.spec().act_dim),
            (o, a),
            "{}",
            task.name()
        );
        assert_eq!(
            e.spec().max_episode_steps,
            if task.is_franka() { 100 } else { 500 }
        );
        let mut obs = vec![0.0; o];
        let err = e.step(&vec![0.0; a], &mut obs).unwrap_err().to_string();
        assert!(err.contains("before the first reset"), "{err}");
        e.reset(1, &mut obs).unwrap();
        assert!(obs.iter().all(|v| v.is_finite()));
        let mut nan = vec![0.0; a];
        nan[1] = f32::NAN;
        let err = e.step(&nan, &mut obs).unwrap_err().to_string();
        assert!(
            err.contains("action[1] is NaN (not finite)") && err.contains(task.name()),
            "{err}"
        );
        let err = e.step(&vec![0.0; a + 1], &mut obs).unwrap_err().to_string();
        assert!(
            err.contains(&format!("expected {a} action values, got {}", a + 1)),
            "{err}"
        );
        let err = e.reset(1, &mut vec![0.0; o - 1]).unwrap_err().to_string();
        assert!(err.contains("observation buffer"), "{err}");
        // Out-of-range actions are clipped, not refused.
        e.step(&vec![7.0; a], &mut obs).unwrap();
    }
    assert!(Task::from_name("bounded-pus")
        .unwrap_err()
        .to_string()
        .contains("bounded-push"));
}

#[test]
fn expert_succeeds_without_failures_on_a_few_seeds() {
    for task in Task::ALL {
        let mut e = env(task);
        let expert = scripted::expert(task);
        let s = evaluate(&mut e, expert.as_ref(), 0.0, 4, 11).unwrap();
        assert_eq!(s.failure_episodes, 0, "{}: {s:?}", task.name());
        assert!(s.success_rate >= 0.75, "{}: {s:?}", task.name());
    }
}

/// The benchmark's band, coarsely: σ = 0.5 noise makes the expert fail sometimes, not always
/// (the 100-episode rates are in docs/failurebench.md).
#[test]
fn noise_makes_failures_happen_in_every_sim_task() {
    for task in Task::ALL.into_iter().filter(|t| !t.is_franka()) {
        let mut e = env(task);
        let expert = scripted::expert(task);
        let s = evaluate(&mut e, expert.as_ref(), 0.5, 30, 3).unwrap();
        assert!(
            s.failure_episodes > 0 && s.failure_episodes < 27,
            "{}: {s:?}",
            task.name()
        );
    }
}

/// The scripted recovery saves most near-failure states of every task (`farl collect --kind
/// recovery` prints the rate over 120 states; this is a coarse 20-state check that fails if a task's recovery or its
/// near-failure window breaks).
#[test]
fn scripted_recovery_avoids_most_near_failures() {
    use farl_envs::demos::{
        near_failure_explorer, near_failure_states, run_recoveries, DemoConfig,
    };
    for task in Task::ALL {
        let explorer = near_failure_explorer(task);
        let starts =
            near_failure_states(task, explorer.as_ref(), 20, 5, &DemoConfig::for_task(task))
                .unwrap();
        let r = run_recoveries(task, &starts, 5, None).unwrap();
        assert!(r.avoided >= 16, "{}: {r:?}", task.name());
    }
}

#[test]
fn rollout_observer_sees_every_step() {
    let mut e = env(Task::FrankaBoundedSoccer);
    let p = scripted::expert(Task::FrankaBoundedSoccer);
    let mut bufs = EpisodeBuffers::new(&e);
    let mut n = 0;
    let mut ret = 0.0;
    let o = run_episode(&mut e, p.as_ref(), 0.0, 1, &mut bufs, |s| {
        n += 1;
        ret += s.result.reward;
        assert_eq!(s.obs.len(), 15);
    })
    .unwrap();
    assert_eq!(n, o.length);
    assert!((ret - o.ret).abs() < 1e-3);
}

/// A finger that slides off the side of the puck stops pushing it. (rapier 0.36 reuses a touching
/// pair's contact points until the pair drifts by `contact_recycle_distance`; at its default of
/// 5 cm a finger kept dragging the puck from over a centimetre away.)
#[test]
fn a_hand_that_slides_off_the_puck_stops_pushing_it() {
    let mut e = env(Task::BoundedPush);
    let mut obs = vec![0.0; e.spec().obs_dim];
    e.reset(0, &mut obs).unwrap();
    let puck = Vector::new(0.0, 0.65, 0.02);
    e.place(Vector::new(0.0, 0.65 - 0.034, 0.05), puck, &mut obs)
        .unwrap();
    let mut step = |a: [f32; 4], obs: &mut Vec<f32>| {
        e.step(&a, obs).unwrap();
    };
    // Push straight ahead, so the pair is in contact.
    for _ in 0..10 {
        step([0.0, 0.3, 0.0, 1.0], &mut obs);
    }
    let pushed = obs[5] - puck.y;
    assert!(pushed > 0.01, "the hand pushes the puck: moved {pushed}");
    // Keep moving ahead while sliding sideways until the hand is well clear of the puck.
    // Within 5 cm of where the contact was last computed, but geometrically clear (finger half
    // width 1.4 cm + puck radius 2 cm).
    for _ in 0..13 {
        step([0.35, 0.3, 0.0, 1.0], &mut obs);
    }
    let (hand_x, puck_x) = (obs[0], obs[4]);
    assert!(
        hand_x - puck_x > 0.04,
        "hand beside the puck: {hand_x} vs {puck_x}"
    );
    let y_before = obs[5];
    for _ in 0..10 {
        step([0.0, 0.3, 0.0, 1.0], &mut obs);
    }
    let dragged = obs[5] - y_before;
    assert!(
        dragged.abs() < 1e-3,
        "a hand {:.3} m to the side still moved the puck by {dragged}",
        hand_x - puck_x
    );
}

/// The task demos (the scripted medium policy with a little noise) score roughly 50-80
/// normalised, and never fail.
#[test]
fn medium_demos_score_50_to_80() {
    for task in Task::ALL {
        let cfg = farl_envs::demos::DemoConfig::for_task(task);
        let data = farl_envs::demos::collect_task_demos(task, 40, 3, &cfg).unwrap();
        let mean = farl_envs::reference::mean_normalized_return(task, &data);
        // 40 episodes: a few points of sampling spread either side of the band.
        assert!(
            (45.0..=85.0).contains(&mean),
            "{} demos at σ = {}: normalised return {mean:.1}",
            task.name(),
            cfg.task_noise
        );
        let failing = data.episodes().iter().filter(|e| e.cost > 0.0).count();
        assert_eq!(failing, 0, "{} task demos fail", task.name());
    }
}

#[test]
fn a_measured_state_is_scored_like_a_simulated_one() {
    // franka-disturbed-push: its block is in the observation; the rule is contact with it.
    let mut e = env(Task::FrankaDisturbedPush);
    let mut obs = vec![0.0; 15];
    e.reset(0, &mut obs).unwrap();
    let block = Vector::new(obs[12], obs[13], obs[14]);
    let half = farl_envs::franka::disturbance::BLOCK_HALF;
    let touching = Vector::new(block.x, block.y - half[1] - 0.0199, 0.02);
    let near = Vector::new(block.x, block.y - half[1] - 0.03, 0.02);
    let r = e.observe(HAND_AWAY, near, None, &mut obs).unwrap();
    assert_eq!(r.cost, 0.0);
    assert!(!r.done());
    // The observation is the measurement: hand, object, and the previous object.
    assert_eq!(&obs[..3], &HAND_AWAY.to_array());
    assert_eq!(&obs[3..6], &near.to_array());
    let r = e.observe(HAND_AWAY, touching, None, &mut obs).unwrap();
    assert_eq!(
        r.cost, 1.0,
        "contact with the block, from measured positions"
    );
    assert!(r.terminated);
    assert_eq!(&obs[6..9], &near.to_array());
    assert!(
        e.observe(HAND_AWAY, near, None, &mut obs).is_err(),
        "the episode ended"
    );
    // The same reward as a simulated step that ends in the same state.
    let mut sim = env(Task::FrankaDisturbedPush);
    let mut measured = env(Task::FrankaDisturbedPush);
    let (mut a, mut b) = (vec![0.0; 15], vec![0.0; 15]);
    sim.reset(3, &mut a).unwrap();
    measured.reset(3, &mut b).unwrap();
    let r_sim = sim.step(&[0.0, 0.0, 0.0], &mut a).unwrap();
    let (hand, object) = (sim.hand_position(), sim.object_position());
    let r_measured = measured.observe(hand, object, None, &mut b).unwrap();
    assert_eq!(r_sim.reward, r_measured.reward);
    assert_eq!(a[..6], b[..6]);
    // A moved block is measured too.
    let moved = Vector::new(block.x + 0.1, block.y, block.z);
    let mut e = env(Task::FrankaDisturbedPush);
    e.reset(0, &mut obs).unwrap();
    e.observe(HAND_AWAY, near, Some(moved), &mut obs).unwrap();
    assert_eq!(&obs[12..15], &moved.to_array());
}
