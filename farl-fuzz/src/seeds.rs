//! Valid inputs of every target, written into `fuzz/corpus/` by `farl-fuzz seed` as the
//! starting points mutations grow from.

use farl_algos::artifacts::{ComponentRecord, Manifest};
use farl_core::registry::PluginKind;
use farl_core::{Dataset, DemoKind, ObsNormalizer, TransitionRef};
use farl_hw::franka::protocol::{
    ControllerMode, MotionGeneratorMode, MoveDeviation, MoveRequest, MoveStatus, Request, Response,
    RobotCommand, RobotState, ROBOT_COMMAND_SIZE, ROBOT_STATE_SIZE,
};
use farl_models::{
    Checkpoint, DynamicsEnsemble, DynamicsEnsembleConfig, GaussianPolicy, GaussianPolicyConfig,
    QNet, QNetConfig, QSafeNet, ValueNet, ValueNetConfig, WorldModel, WorldModelConfig,
};

/// Two short episodes (a task and a failure), 3-D observations, 2-D actions.
pub fn tiny_dataset() -> Dataset {
    let mut d = Dataset::new("bounded-push", 3, 2);
    for e in 0..2u32 {
        let kind = [DemoKind::Task, DemoKind::Failure][e as usize];
        for t in 0..3 {
            let x = e as f32 + 0.25 * t as f32;
            let last = t == 2;
            d.push(TransitionRef {
                obs: &[x, -x, 0.5],
                action: &[0.1, -0.3],
                reward: 0.5,
                cost: (last && e == 1) as u8 as f32,
                next_obs: &[x + 0.25, -x, 0.5],
                terminated: last && e == 1,
                truncated: last && e == 0,
                episode: e,
                kind,
            })
            .expect("a valid transition");
        }
    }
    d
}

/// `d` as the bytes of an MCAP file, its chunks compressed with `compression`.
pub fn dataset_bytes(d: &Dataset, compression: Option<mcap::Compression>) -> Vec<u8> {
    let dir = std::env::temp_dir().join(format!("farl-fuzz-seed-{}", std::process::id()));
    let path = dir.join("d.mcap");
    d.save_mcap(&path).expect("a dataset saves");
    let farl_written = std::fs::read(&path).expect("just written");
    let _ = std::fs::remove_dir_all(&dir);
    if matches!(compression, Some(mcap::Compression::Lz4)) {
        return farl_written;
    }
    // The same file as another writer would write it.
    let file = farl_core::io::mcap_json::McapFile::from_bytes("seed", farl_written.clone())
        .expect("just written");
    let meta = file
        .metadata(farl_core::dataset::DATASET_PROFILE)
        .expect("metadata")
        .expect("farl metadata");
    let mut out = std::io::Cursor::new(Vec::new());
    let mut w = mcap::WriteOptions::new()
        .profile(farl_core::dataset::DATASET_PROFILE)
        .compression(compression)
        .create(&mut out)
        .expect("an in-memory writer");
    for m in mcap::MessageStream::new(&farl_written).expect("just written") {
        w.write(&m.expect("a message")).expect("in memory");
    }
    w.write_metadata(&mcap::records::Metadata {
        name: farl_core::dataset::DATASET_PROFILE.into(),
        metadata: meta,
    })
    .expect("in memory");
    w.finish().expect("in memory");
    drop(w);
    out.into_inner()
}

fn checkpoint_bytes<N: Checkpoint>(net: &N) -> Vec<u8> {
    let path =
        std::env::temp_dir().join(format!("farl-fuzz-{}-{}.ckpt", N::KIND, std::process::id()));
    net.save(&path).expect("a checkpoint saves");
    let bytes = std::fs::read(&path).expect("just written");
    let _ = std::fs::remove_file(&path);
    bytes
}

/// A small checkpoint of every network kind.
pub fn checkpoints() -> Vec<(&'static str, Vec<u8>)> {
    let mut wm = WorldModelConfig::new(3, 2);
    (wm.latent, wm.hidden, wm.simnorm_group) = (8, 8, 4);
    let q = QNetConfig::new(3, 2).hidden(&[4]);
    let mut q_safe = q.clone();
    q_safe.out_activation = farl_models::nn::Activation::Sigmoid;
    let mut dynamics = DynamicsEnsembleConfig::new(3, 2);
    (dynamics.members, dynamics.hidden) = (2, vec![4]);
    let mut value = ValueNetConfig::new(3);
    value.hidden = vec![4];
    vec![
        (
            GaussianPolicy::KIND,
            checkpoint_bytes(&GaussianPolicy::new(
                GaussianPolicyConfig::new(3, 2).hidden(&[4]),
                0,
            )),
        ),
        (
            ValueNet::KIND,
            checkpoint_bytes(&ValueNet::new(value, 0).expect("valid")),
        ),
        (
            QNet::KIND,
            checkpoint_bytes(&QNet::new(q, 0).expect("valid")),
        ),
        (
            QSafeNet::KIND,
            checkpoint_bytes(&QSafeNet::new(q_safe, 0).expect("valid")),
        ),
        (
            DynamicsEnsemble::KIND,
            checkpoint_bytes(&DynamicsEnsemble::new(dynamics, 0).expect("valid")),
        ),
        (
            WorldModel::KIND,
            checkpoint_bytes(&WorldModel::new(wm, 0).expect("valid")),
        ),
    ]
}

/// A sealed manifest with a task policy, a critic and a recovery record.
pub fn manifest() -> String {
    let mut m = Manifest::new(
        "bounded-push",
        3,
        2,
        ObsNormalizer::identity(3),
        Some(100.0),
    );
    for (kind, name, threshold) in [
        (PluginKind::Offline, "uni-o4", None),
        (PluginKind::Critic, "world-model", Some(0.2)),
        (PluginKind::Recovery, "learned", None),
    ] {
        m.set_record(
            kind,
            ComponentRecord {
                name: name.into(),
                config: toml_table("horizon = 10\ngamma_risk = 0.9\nhidden = [64, 64]"),
                threshold,
                metrics: farl_core::Metrics::new().with("auc", 0.9),
            },
        );
    }
    m.complete = true;
    let dir = std::env::temp_dir().join(format!("farl-fuzz-manifest-{}", std::process::id()));
    m.save(&dir).expect("a manifest saves");
    let text = std::fs::read_to_string(dir.join(farl_algos::artifacts::MANIFEST)).expect("written");
    let _ = std::fs::remove_dir_all(&dir);
    text
}

fn toml_table(text: &str) -> toml::Table {
    text.parse().expect("valid TOML")
}

/// The experiment config of every built-in method, and the default pre-training config.
pub fn configs() -> Vec<(String, String)> {
    let mut out: Vec<_> = farl_algos::methods::METHODS
        .iter()
        .map(|m| {
            (
                m.name.to_string(),
                m.experiment("bounded-push", 1).to_toml_string(),
            )
        })
        .collect();
    let pretrain = farl_algos::pretrain::PretrainConfig::default();
    out.push((
        "pretrain".into(),
        toml::to_string(&pretrain).expect("the default pre-training config serialises"),
    ));
    out
}

/// A service stream of every request, and one of responses.
pub fn service_streams() -> Vec<(&'static str, Vec<u8>)> {
    let dev = MoveDeviation {
        translation: 10.0,
        rotation: 3.12,
        elbow: 2.0 * std::f64::consts::PI,
    };
    let requests = [
        Request::Connect {
            version: farl_hw::franka::protocol::PROTOCOL_VERSION,
            udp_port: 4000,
        },
        Request::SetJointImpedance([3000.0; 7]),
        Request::SetCartesianImpedance([3000.0, 3000.0, 3000.0, 300.0, 300.0, 300.0]),
        Request::Move(MoveRequest {
            controller_mode: ControllerMode::JointImpedance,
            motion_generator_mode: MotionGeneratorMode::CartesianVelocity,
            max_path_deviation: dev,
            max_goal_pose_deviation: dev,
        }),
        Request::StopMove,
        Request::AutomaticErrorRecovery,
    ];
    let responses = [
        Response::Move(MoveStatus::MotionStarted),
        Response::Move(MoveStatus::Success),
    ];
    let mut req: Vec<u8> = Vec::new();
    for (i, r) in requests.iter().enumerate() {
        req.extend(r.encode(i as u32));
    }
    let mut resp: Vec<u8> = Vec::new();
    for (i, r) in responses.iter().enumerate() {
        resp.extend(r.encode(i as u32));
    }
    vec![("requests", req), ("responses", resp)]
}

/// A robot state and a command datagram.
pub fn realtime_datagrams() -> Vec<(&'static str, Vec<u8>)> {
    let mut state = [0u8; ROBOT_STATE_SIZE];
    RobotState::default().encode(&mut state);
    let mut command = [0u8; ROBOT_COMMAND_SIZE];
    let c = RobotCommand {
        message_id: 7,
        o_dp_ee_c: [0.01, 0.0, -0.02, 0.0, 0.0, 0.1],
        ..RobotCommand::default()
    };
    c.encode(&mut command);
    vec![("state", state.to_vec()), ("command", command.to_vec())]
}

/// Every seed, by target name and file name.
pub fn all() -> Vec<(&'static str, String, Vec<u8>)> {
    let d = tiny_dataset();
    let mut out = vec![
        (
            "mcap_dataset",
            "lz4.mcap".to_string(),
            dataset_bytes(&d, Some(mcap::Compression::Lz4)),
        ),
        (
            "mcap_dataset",
            "zstd.mcap".to_string(),
            dataset_bytes(&d, Some(mcap::Compression::Zstd)),
        ),
        (
            "mcap_dataset",
            "plain.mcap".to_string(),
            dataset_bytes(&d, None),
        ),
        (
            "manifest",
            "manifest.json".to_string(),
            manifest().into_bytes(),
        ),
    ];
    for (kind, bytes) in checkpoints() {
        out.push(("checkpoint", format!("{kind}.ckpt"), bytes));
    }
    for (name, text) in configs() {
        out.push(("config", format!("{name}.toml"), text.into_bytes()));
    }
    for (name, bytes) in service_streams() {
        out.push(("fci_service", format!("{name}.bin"), bytes));
    }
    for (name, bytes) in realtime_datagrams() {
        out.push(("fci_realtime", format!("{name}.bin"), bytes));
    }
    out
}
