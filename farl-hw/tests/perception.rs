//! The `perception` estimator in a RobotEnv on the simulated Panda: poses sent over UDP by
//! another thread are the scene the task is scored on, and a stale pose stops the arm.

use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use farl_core::Env;
use farl_hw::env::{
    AutoOperator, PerceivedScene, PerceptionConfig, RobotEnv, RobotEnvConfig, TaskFrame,
};
use farl_hw::sim_panda::{SimPanda, SimPandaConfig};

const OBJECT: [f64; 3] = [0.05, 0.62, 0.02];

/// Sends the object's pose every 10 ms until `stop`.
fn sender(to: String, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut t = 0.0;
        while !stop.load(Ordering::Relaxed) {
            let msg = format!(
                "{{\"v\":1,\"t\":{t},\"id\":\"object\",\"p\":[{},{},{}],\"c\":0.9}}",
                OBJECT[0], OBJECT[1], OBJECT[2]
            );
            tx.send_to(msg.as_bytes(), &to).unwrap();
            t += 0.01;
            std::thread::sleep(Duration::from_millis(10));
        }
    })
}

#[test]
fn received_poses_are_the_scene_and_a_stale_pose_stops_the_arm() {
    let cfg = PerceptionConfig {
        listen: "127.0.0.1:0".into(),
        max_age_ms: 200,
        ..PerceptionConfig::default()
    };
    let scene = PerceivedScene::new("franka-fragile-push-wall", &cfg).unwrap();
    let addr = scene.addr().to_string();
    let mut env = RobotEnv::new(
        Box::new(SimPanda::new(&SimPandaConfig::default())),
        Box::new(scene),
        Box::new(AutoOperator),
        TaskFrame::failurebench_table(),
        RobotEnvConfig::default(),
    )
    .unwrap();
    let mut obs = vec![0.0; env.spec().obs_dim];
    // Without a sender the reset waits, then names the stale object.
    let err = env.reset(0, &mut obs).unwrap_err().to_string();
    assert!(
        err.contains("`object` pose is stale: never received"),
        "{err}"
    );

    let stop = Arc::new(AtomicBool::new(false));
    let thread = sender(addr, stop.clone());
    env.reset(0, &mut obs).unwrap();
    for _ in 0..5 {
        let r = env.step(&[0.0, 1.0, 0.0], &mut obs).unwrap();
        assert!(!r.done());
        let seen: Vec<f64> = obs[3..6].iter().map(|&v| v as f64).collect();
        for (s, o) in seen.iter().zip(OBJECT) {
            assert!(
                (s - o).abs() < 1e-6,
                "the object is where it was measured: {seen:?}"
            );
        }
    }
    stop.store(true, Ordering::Relaxed);
    thread.join().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let before = env
        .robot_mut()
        .read_state()
        .unwrap()
        .ee_pose
        .translation
        .vector;
    let err = env
        .step(&[0.0, 1.0, 0.0], &mut obs)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("stale") && err.contains("the arm was stopped"),
        "{err}"
    );
    // The hand was moving at full speed; the stop brings it to rest at once (no further
    // period of motion on the stale scene).
    let robot = env.robot_mut();
    robot.wait_for(0.1).unwrap();
    let early = robot.read_state().unwrap().ee_twist.linear.norm();
    robot.wait_for(1.0).unwrap();
    let state = robot.read_state().unwrap();
    let speed = state.ee_twist.linear.norm();
    let travelled = (state.ee_pose.translation.vector - before).norm();
    assert!(speed < 1e-3, "the hand still moves at {speed} m/s");
    assert!(
        early < 0.05,
        "0.1 s after the stop the hand moves at {early} m/s"
    );
    // One more commanded period at 0.25 m/s would be 5 cm; the ramp-down alone is millimetres.
    assert!(
        travelled < 0.01,
        "the hand went {travelled} m after the stale pose"
    );
    // The episode is over: no step before a reset.
    assert!(env.step(&[0.0; 3], &mut obs).is_err());
}
