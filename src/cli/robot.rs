//! `farl robot ...`: the hardware side (docs/hardware.md). `mock-franka` serves a mock Franka on
//! loopback, `drive` runs episodes of a Franka-twin task on a robot through `RobotEnv`, `bench`
//! measures the 1 kHz loop against an in-process mock.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use farl_hw::franka::bench::run_loop_benchmark;
use farl_hw::franka::protocol::MoveStatus;
use farl_hw::mock::{Burst, Faults, MockConfig, MockFranka, MockMode, MotionTick};

#[derive(Args, Debug)]
pub struct RobotArgs {
    #[command(subcommand)]
    command: RobotCommand,
}

#[derive(Subcommand, Debug)]
enum RobotCommand {
    /// Serve a mock Franka (FCI-style protocol v5) with optional fault injection.
    MockFranka(Box<MockArgs>),
    /// Run episodes of a Franka-twin task on a robot and print returns, failures, interventions.
    Drive(DriveArgs),
    /// Benchmark the 1 kHz loop (per-cycle compute time, jitter) against an in-process mock.
    Bench(BenchArgs),
}

#[derive(Args, Debug)]
struct MockArgs {
    /// Address to listen on (loopback; port 0 picks a free one and prints it).
    #[arg(long, default_value = "127.0.0.1:1337")]
    listen: SocketAddr,
    /// Advance one tick per command instead of every millisecond.
    #[arg(long)]
    lockstep: bool,
    /// Disconnect a client that has not sent its Connect request after this many seconds.
    #[arg(long, default_value_t = 5.0, value_parser = super::args::seconds)]
    handshake_timeout: f64,
    /// Disconnect a connected client silent on TCP and UDP for this many seconds.
    #[arg(long, default_value_t = 300.0, value_parser = super::args::seconds)]
    idle_timeout: f64,
    /// Seed of the random faults.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Probability a state datagram is dropped.
    #[arg(long, default_value_t = 0.0, value_parser = super::args::probability)]
    state_drop: f64,
    /// Probability a command is discarded as lost.
    #[arg(long, default_value_t = 0.0, value_parser = super::args::probability)]
    command_drop: f64,
    /// Burst of dropped states, AT:LEN in motion ticks (repeatable).
    #[arg(long)]
    state_burst: Vec<Burst>,
    /// Burst of discarded commands, AT:LEN in motion ticks (repeatable).
    #[arg(long)]
    command_burst: Vec<Burst>,
    /// Probability per tick that a random command burst starts.
    #[arg(long, default_value_t = 0.0, value_parser = super::args::probability)]
    random_burst_prob: f64,
    /// Length of random command bursts.
    #[arg(long, default_value_t = 0)]
    random_burst_len: u64,
    /// Delay before each state, µs.
    #[arg(long, default_value_t = 0)]
    delay_us: u64,
    /// Probability a state is sent after the next one.
    #[arg(long, default_value_t = 0.0, value_parser = super::args::probability)]
    reorder: f64,
    /// Probability a state is sent twice.
    #[arg(long, default_value_t = 0.0, value_parser = super::args::probability)]
    duplicate: f64,
    /// Stop the state stream at this motion tick.
    #[arg(long)]
    stop_stream_at: Option<u64>,
    /// Send a datagram of LEN bytes instead of the state at motion tick AT (AT:LEN).
    #[arg(long)]
    malformed_at: Option<Burst>,
    /// Close the TCP connection at this motion tick.
    #[arg(long)]
    tcp_close_at: Option<u64>,
    /// Force a Cartesian reflex at this motion tick (of every motion).
    #[arg(long)]
    reflex_at: Option<u64>,
    /// Force one Cartesian reflex at MOTION:TICK (the MOTION-th Move since the mock started,
    /// from 0; repeatable).
    #[arg(long)]
    reflex_in_motion: Vec<MotionTick>,
    /// Press the user stop at this motion tick.
    #[arg(long)]
    user_stop_at: Option<u64>,
    /// Reject every Move with this status (e.g. CommandNotPossibleRejected).
    #[arg(long)]
    reject_move: Option<String>,
    /// Protocol version the server speaks.
    #[arg(long, default_value_t = farl_hw::franka::protocol::PROTOCOL_VERSION)]
    version: u16,
    /// Put a Franka twin's objects on the mock's table (`franka-fragile-push-wall`, ...): they
    /// move with the mock arm's hand and are published as pose messages to `--scene-poses-to`,
    /// for `--estimator perception`; the `mock-scene` operator resets them.
    #[arg(long, requires = "scene_poses_to")]
    scene: Option<String>,
    /// Where the scene's pose messages go (the perception estimator's listen address).
    #[arg(long, requires = "scene")]
    scene_poses_to: Option<SocketAddr>,
    /// Where the scene takes reset requests (loopback; port 0 picks one and prints it).
    #[arg(long, default_value = "127.0.0.1:0")]
    scene_control: SocketAddr,
    /// A person moves the scene's obstacle about every EVERY_SECS scene seconds by METRES, in a
    /// random direction: EVERY_SECS:METRES.
    #[arg(long, requires = "scene")]
    disturb_obstacle: Option<farl_hw::mock::Disturbance>,
}

#[derive(Args, Debug)]
struct BenchArgs {
    /// Robot seconds to run.
    #[arg(long, default_value_t = 10.0, value_parser = super::args::seconds)]
    seconds: f64,
    /// Also run against a lockstep mock (compute time without the 1 kHz pacing).
    #[arg(long)]
    lockstep: bool,
    /// SCHED_FIFO priority of the real-time thread (needs CAP_SYS_NICE).
    #[arg(long)]
    rt_priority: Option<i32>,
}

#[derive(Args, Debug)]
struct DriveArgs {
    /// Registered robot (`franka`, `sim-panda`, ...).
    #[arg(long, default_value = "franka")]
    robot: String,
    /// Robot address (franka).
    #[arg(long)]
    addr: Option<String>,
    /// Franka-twin task.
    #[arg(long, default_value = "franka-fragile-push-wall")]
    task: String,
    /// `expert`, `recovery` or `random` (scripted), or a `farl pretrain` output folder (its task
    /// policy).
    #[arg(long, default_value = "expert")]
    policy: String,
    /// Episodes to run.
    #[arg(long, default_value_t = 10, value_parser = super::args::count)]
    episodes: usize,
    /// Seed of the episodes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Who resets the scene after a failure: `auto` (simulated scene), `terminal` (a person) or
    /// `mock-scene` (the objects of `farl robot mock-franka --scene`).
    #[arg(long, default_value = "auto")]
    operator: String,
    /// `mock-scene`: where the mock's scene takes reset requests (the mock prints it).
    #[arg(long)]
    scene_control: Option<String>,
    /// How the scene is estimated: `twin` (simulated objects) or `perception` (object poses
    /// over UDP, see docs/hardware.md).
    #[arg(long, default_value = "twin")]
    estimator: String,
    /// `perception`: the UDP address poses arrive on.
    #[arg(long, default_value = "127.0.0.1:5005")]
    perception_listen: String,
    /// `perception`: a pose older than this is stale and stops the arm, ms.
    #[arg(long, default_value_t = 500, value_parser = super::args::count_u64)]
    max_pose_age_ms: u64,
}

pub fn run(args: RobotArgs) -> anyhow::Result<()> {
    match args.command {
        RobotCommand::MockFranka(a) => mock_franka(*a),
        RobotCommand::Bench(a) => bench(a),
        RobotCommand::Drive(a) => drive(a),
    }
}

fn parse_move_status(name: &str) -> anyhow::Result<MoveStatus> {
    MoveStatus::ALL
        .iter()
        .copied()
        .find(|s| s.name() == name)
        .with_context(|| {
            let names: Vec<&str> = MoveStatus::ALL.iter().map(|s| s.name()).collect();
            format!("unknown Move status `{name}`; one of {}", names.join(", "))
        })
}

fn mock_franka(a: MockArgs) -> anyhow::Result<()> {
    if !a.listen.ip().is_loopback() {
        bail!("the mock listens on loopback only, got {}", a.listen);
    }
    let faults = Faults {
        state_drop_prob: a.state_drop,
        command_drop_prob: a.command_drop,
        state_bursts: a.state_burst,
        command_bursts: a.command_burst,
        random_burst_prob: a.random_burst_prob,
        random_burst_len: a.random_burst_len,
        delay_us: a.delay_us,
        reorder_prob: a.reorder,
        duplicate_prob: a.duplicate,
        stop_stream_at: a.stop_stream_at,
        malformed_state_at: a.malformed_at.map(|b| (b.at, b.len as usize)),
        tcp_close_at: a.tcp_close_at,
        reflex_at: a.reflex_at,
        reflexes: a.reflex_in_motion.clone(),
        user_stop_at: a.user_stop_at,
        reject_move: a
            .reject_move
            .as_deref()
            .map(parse_move_status)
            .transpose()?,
        report_controller: None,
        version: a.version,
    };
    faults.validate().map_err(anyhow::Error::msg)?;
    let mode = if a.lockstep {
        MockMode::Lockstep
    } else {
        MockMode::FreeRunning
    };
    if !a.scene_control.ip().is_loopback() {
        bail!(
            "the mock's scene listens on loopback only, got {}",
            a.scene_control
        );
    }
    let scene = match (&a.scene, a.scene_poses_to) {
        (Some(task), Some(poses_to)) => Some(farl_hw::mock::MockSceneConfig {
            task: task.clone(),
            poses_to,
            control: a.scene_control,
            seed: a.seed,
            disturbance: a.disturb_obstacle,
        }),
        _ => None,
    };
    let mock = MockFranka::start(MockConfig {
        mode,
        faults,
        seed: a.seed,
        listen: a.listen,
        handshake_timeout: Duration::from_secs_f64(a.handshake_timeout),
        idle_timeout: Duration::from_secs_f64(a.idle_timeout),
        scene,
        ..MockConfig::default()
    })
    .with_context(|| format!("starting the mock on {}", a.listen))?;
    // Scripts wait for this line to learn the port.
    println!("mock-franka listening on {} ({mode:?})", mock.addr());
    if let (Some(control), Some(task)) = (mock.scene_control(), &a.scene) {
        println!("mock-franka scene {task}: reset requests on {control}");
    }
    watch(&mock);
    Ok(())
}

/// Prints a line whenever the mock's motions, StopMoves or reflexes change (what a test of a
/// clean stop reads), until the server ends. Output errors (a reader gone) are ignored.
fn watch(mock: &MockFranka) {
    use std::io::Write;
    let mut last = String::new();
    let mut last_scene = (0, 0);
    while !mock.finished() {
        let s = mock.stats();
        let line = format!(
            "mock: motions started {} finished {}, StopMoves {}, reflexes {}, last commanded speed {:.4} m/s",
            s.motions_started,
            s.motions_finished,
            s.stop_moves,
            s.reflexes.len(),
            s.last_commanded_speed
        );
        if line != last {
            let mut out = std::io::stdout();
            let _ = writeln!(out, "{line}");
            let _ = out.flush();
            last = line;
        }
        // A line per reset or obstacle move (physics steps alone do not make one).
        let scene = (s.scene.resets, s.scene.disturbances);
        if scene != (0, 0) && scene != last_scene {
            let mut out = std::io::stdout();
            let _ = writeln!(
                out,
                "mock scene: steps {}, resets {}, obstacle moves {}",
                s.scene.steps, s.scene.resets, s.scene.disturbances
            );
            let _ = out.flush();
            last_scene = scene;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn bench(a: BenchArgs) -> anyhow::Result<()> {
    let mut modes = vec![MockMode::FreeRunning];
    if a.lockstep {
        modes.push(MockMode::Lockstep);
    }
    for mode in modes {
        let report = run_loop_benchmark(a.seconds, mode, a.rt_priority)?;
        println!("{report}\n");
    }
    Ok(())
}

fn drive(a: DriveArgs) -> anyhow::Result<()> {
    use farl_core::{ActMode, Env};

    let task = farl_envs::Task::from_name(&a.task)?;
    let policy = match a.policy.as_str() {
        "expert" | "recovery" | "random" => farl_envs::scripted::by_name(task, &a.policy)?,
        // A `farl pretrain` folder: its task policy, which must have been trained for this task.
        path => Box::new(
            farl_algos::artifacts::load_task_policy(std::path::Path::new(path), &a.task)
                .with_context(|| {
                    format!("--policy `{path}`: loading the pre-trained task policy")
                })?,
        ),
    };
    let mut robot = farl_core::PluginRef::named(&a.robot);
    match (a.robot.as_str(), &a.addr) {
        ("franka", addr) => {
            let addr = addr.clone().unwrap_or_else(|| "127.0.0.1:1337".into());
            robot
                .config
                .insert("addr".into(), toml::Value::String(addr));
        }
        (_, Some(_)) => bail!("--addr applies to the franka robot only"),
        _ => {}
    }
    // The same `robot` env `farl finetune --config` builds.
    let cfg = farl_hw::env::RobotEnvPluginConfig {
        task: a.task.clone(),
        robot,
        estimator: a.estimator.clone(),
        operator: a.operator.clone(),
        scene_control: a.scene_control.clone(),
        perception: farl_hw::env::PerceptionConfig {
            listen: a.perception_listen.clone(),
            max_age_ms: a.max_pose_age_ms,
            ..Default::default()
        },
    };
    let mut env = farl_hw::env::plugin::build_robot_env(&cfg, a.seed)
        .with_context(|| format!("connecting robot `{}`", a.robot))?;
    super::interrupt::install();
    let mut rng = farl_core::rng::rng_from_seed(a.seed);
    let mut obs = vec![0.0; env.spec().obs_dim];
    let mut act = vec![0.0; env.spec().act_dim];
    let (mut returns, mut failures, mut successes) = (Vec::new(), 0usize, 0usize);
    for ep in 0..a.episodes {
        let reflexes = env.reflexes_recovered();
        let seed = farl_core::rng::derive_seed(a.seed, ep as u64);
        env.reset(seed, &mut obs)
            .with_context(|| format!("episode {ep}: reset"))?;
        let (mut ret, mut steps, mut failed, mut success) = (0.0f32, 0usize, false, false);
        let outcome = loop {
            if super::interrupt::requested() {
                println!("interrupted in episode {ep} after {steps} steps: stopping the arm");
                // Closing stops the motion: the hand ramps to zero and the motion finishes.
                env.close().context("stopping the arm")?;
                bail!("interrupted; the arm was stopped");
            }
            policy.act(&obs, ActMode::Mean, &mut rng, &mut act)?;
            // A broken policy is the policy's fault, not a failure episode of the robot's.
            if let Some(i) = act.iter().position(|a| !a.is_finite()) {
                bail!(
                    "the policy produced a non-finite action (action[{i}] = {}) in episode {ep} at step {steps}",
                    act[i]
                );
            }
            match env.step(&act, &mut obs) {
                Ok(r) => {
                    ret += r.reward;
                    steps += 1;
                    failed |= r.is_failure();
                    success = r.success;
                    if r.done() {
                        break None;
                    }
                }
                Err(e) => break Some(e),
            }
        };
        if let Some(e) = &outcome {
            failed = true;
            println!("episode {ep}: robot error after {steps} steps: {e}");
        }
        let recovered = env.reflexes_recovered() - reflexes;
        if recovered > 0 {
            println!("episode {ep}: {recovered} reflex(es) recovered (homing retried, or the episode cut short)");
        }
        failures += usize::from(failed);
        successes += usize::from(success);
        returns.push(ret);
        println!(
            "episode {ep}: return {ret:8.2}  steps {steps:3}  failure {}  success {}  interventions so far {}",
            if failed { "yes" } else { "no " },
            if success { "yes" } else { "no " },
            env.interventions()
        );
    }
    let (interventions, reflexes) = (env.interventions(), env.reflexes_recovered());
    drop(env);
    let mean = returns.iter().sum::<f32>() / returns.len().max(1) as f32;
    println!(
        "{} episodes of {} on {}: mean return {mean:.2}, failure episodes {failures}, successes {successes}, interventions {interventions}, reflexes recovered {reflexes}",
        a.episodes,
        a.task,
        a.robot,
    );
    Ok(())
}
