//! External perception end to end, three processes over loopback: `examples/pose_sender.py`
//! publishes object poses, `farl robot drive --estimator perception` scores a Franka-twin
//! episode on them against `farl robot mock-franka`, and once the sender stops the stale pose
//! stops the arm and is reported.

mod common;

use std::process::{Command, Stdio};

/// A free UDP port on loopback (bound, read and released).
fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn sender(port: u16, duration: &str) -> common::KillOnDrop {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/pose_sender.py");
    common::KillOnDrop(
        Command::new("python3")
            .args([script, "--to", &format!("127.0.0.1:{port}")])
            .args(["--static", "0.0", "0.55", "0.02", "--rate", "50"])
            .args(["--duration", duration])
            .stderr(Stdio::null())
            .spawn()
            .expect("python3 runs examples/pose_sender.py"),
    )
}

fn drive(addr: &str, port: u16, episodes: &str) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(["robot", "drive", "--addr", addr, "--episodes", episodes])
        .args(["--estimator", "perception"])
        .args(["--perception-listen", &format!("127.0.0.1:{port}")])
        .args(["--max-pose-age-ms", "300"])
        .output()
        .unwrap()
}

#[test]
fn poses_from_the_python_sender_drive_an_episode_and_stale_ones_stop_it() {
    let (_mock, addr) = common::mock_franka();
    let port = free_udp_port();
    let _sender = sender(port, "120");
    let out = drive(&addr, port, "1");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("episode 0: return"), "{stdout}");
    assert!(!stdout.contains("robot error"), "{stdout}");

    // A sender that stops after a second: the step (or the reset) that comes next finds the
    // pose stale, stops the arm and says so; the drive fails at the reset that finds none.
    let port = free_udp_port();
    let _sender = sender(port, "1");
    // Enough episodes that a reset always comes after the poses stop, whatever the pace.
    let out = drive(&addr, port, "20");
    let all =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{all}");
    assert!(all.contains("`object` pose is stale"), "{all}");
    assert!(all.contains("the arm was stopped"), "{all}");
}

/// The mock's own objects as the estimator's: `farl robot mock-franka --scene` publishes the
/// poses of the objects its arm pushes, and the `mock-scene` operator puts them at each
/// episode's layout. The expert succeeds only if the poses follow what the mock arm does.
#[test]
fn the_mock_scenes_objects_are_what_the_perception_estimator_sees() {
    let port = free_udp_port();
    let (_mock, addr, lines) = common::mock_franka_watched(&[
        "--scene",
        "franka-fragile-push-wall",
        "--scene-poses-to",
        &format!("127.0.0.1:{port}"),
    ]);
    let control = lines
        .recv_timeout(std::time::Duration::from_secs(10))
        .expect("the mock prints its scene's control address");
    let control = control
        .split_whitespace()
        .last()
        .filter(|w| w.starts_with("127.0.0.1:"))
        .unwrap_or_else(|| panic!("no scene address in `{control}`"))
        .to_string();
    let out = Command::new(env!("CARGO_BIN_EXE_farl"))
        .args(["robot", "drive", "--addr", &addr, "--episodes", "4"])
        .args(["--policy", "expert", "--estimator", "perception"])
        .args(["--perception-listen", &format!("127.0.0.1:{port}")])
        .args(["--operator", "mock-scene", "--scene-control", &control])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let successes: usize = text
        .split("successes ")
        .nth(1)
        .and_then(|t| t.split(',').next())
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("no successes in `{text}`"));
    assert!(successes >= 3, "{text}");
    std::thread::sleep(std::time::Duration::from_millis(100));
    let resets = lines
        .try_iter()
        .filter(|l| l.starts_with("mock scene:"))
        .last()
        .expect("the mock reports its scene");
    assert!(
        resets.contains("resets 4,"),
        "one layout per episode: {resets}"
    );
}
