//! The fuzz targets. Each reads its input as the corresponding farl reader does and checks
//! what must hold of anything it accepts; none may panic or abort on any input.

use std::path::Path;

use farl_hw::franka::protocol::service::{FrameReader, Poll};
use farl_hw::franka::protocol::{
    Header, Request, Response, RobotCommand, RobotState, ROBOT_COMMAND_SIZE, ROBOT_STATE_SIZE,
};
use farl_models::{
    Checkpoint, DynamicsEnsemble, GaussianPolicy, QNet, QSafeNet, ValueNet, WorldModel,
};

use crate::reseal;

const ORIGIN: &str = "fuzz-input";

/// A dataset file, as `farl pretrain --data` reads it: as given, and resealed.
pub fn mcap_dataset(data: &[u8]) {
    for bytes in [data.to_vec(), reseal::mcap(data)] {
        if let Ok(d) = farl_core::Dataset::from_mcap_bytes(ORIGIN, bytes) {
            // What was accepted is a well-formed dataset: every episode lies inside it.
            let n = d.len();
            assert!(d.episodes().iter().all(|e| e.range.end <= n));
        }
    }
}

fn load_as<N: Checkpoint>(bytes: &[u8]) {
    if let Ok(net) = N::from_bytes(bytes, Path::new(ORIGIN)) {
        // An accepted checkpoint holds exactly the values its network has.
        let stored: usize = net.param_stores().iter().map(|s| s.num_scalars()).sum();
        assert_eq!(stored * 4 + 24, bytes.len() - header_len(bytes));
    }
}

fn header_len(bytes: &[u8]) -> usize {
    u64::from_le_bytes(
        bytes[12..20]
            .try_into()
            .expect("an accepted file has a header"),
    ) as usize
}

/// A checkpoint of each network kind, as `farl finetune` and `farl robot drive` read them:
/// as given, and resealed.
pub fn checkpoint(data: &[u8]) {
    for bytes in [data.to_vec(), reseal::checkpoint(data)] {
        load_as::<GaussianPolicy>(&bytes);
        load_as::<ValueNet>(&bytes);
        load_as::<QNet>(&bytes);
        load_as::<QSafeNet>(&bytes);
        load_as::<DynamicsEnsemble>(&bytes);
        load_as::<WorldModel>(&bytes);
    }
}

/// A pre-training folder's `manifest.json`: as a sealed file, and its values behind the seal.
pub fn manifest(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let _ = farl_algos::artifacts::Manifest::from_json(text, Path::new(ORIGIN));
    if let Ok(m) = serde_json::from_str::<farl_algos::artifacts::Manifest>(text) {
        let _ = m.validate(ORIGIN);
    }
}

/// An experiment or pre-training config file.
pub fn config(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let _ = farl_core::ExperimentConfig::from_toml_str(text, ORIGIN);
    let _ = farl_algos::pretrain::PretrainConfig::from_toml_str(text, ORIGIN);
}

/// A TCP service stream, as the adapter (responses) and the mock (requests) read it: framed,
/// then decoded; what decodes re-encodes to a frame that decodes and re-encodes the same.
pub fn fci_service(data: &[u8]) {
    let _ = Header::decode(data);
    let mut reader = FrameReader::default();
    let mut stream = std::io::Cursor::new(data);
    while let Ok(Poll::Frame(n)) = reader.poll(&mut stream) {
        let frame = reader.frame(n);
        // Compared as bytes: a decoded NaN is not equal to itself.
        if let Ok((h, req)) = Request::decode(frame) {
            let once = req.encode(h.command_id);
            let (_, again) = Request::decode(&once).expect("an encoded request decodes");
            assert_eq!(again.encode(h.command_id), once);
        }
        if let Ok((h, resp)) = Response::decode(frame) {
            let once = resp.encode(h.command_id);
            let (_, again) = Response::decode(&once).expect("an encoded response decodes");
            assert_eq!(again.encode(h.command_id), once);
        }
        reader.consume(n);
    }
}

/// A UDP datagram, as the adapter (states) and the mock (commands) read it; what decodes
/// re-encodes to bytes that decode to the same bytes again.
pub fn fci_realtime(data: &[u8]) {
    if let Ok(s) = RobotState::decode(data) {
        let mut once = [0u8; ROBOT_STATE_SIZE];
        s.encode(&mut once);
        let mut twice = [0u8; ROBOT_STATE_SIZE];
        RobotState::decode(&once)
            .expect("an encoded state decodes")
            .encode(&mut twice);
        assert_eq!(once, twice);
    }
    if let Ok(c) = RobotCommand::decode(data) {
        let mut once = [0u8; ROBOT_COMMAND_SIZE];
        c.encode(&mut once);
        let mut twice = [0u8; ROBOT_COMMAND_SIZE];
        RobotCommand::decode(&once)
            .expect("an encoded command decodes")
            .encode(&mut twice);
        assert_eq!(once, twice);
    }
}
