//! Checkpoints: exact round trips for every network, and clear refusals of corrupt, truncated,
//! foreign or differently shaped files.

use farl_core::{ActMode, Policy};
use farl_models::nn::ParamStore;
use farl_models::{
    Checkpoint, DynamicsEnsemble, DynamicsEnsembleConfig, GaussianPolicy, GaussianPolicyConfig,
    QNet, QNetConfig, QSafeNet, ValueNet, ValueNetConfig, WorldModel, WorldModelConfig,
};
use ndarray::Array2;

fn flats(stores: Vec<&ParamStore>) -> Vec<Vec<f32>> {
    stores.iter().map(|s| s.flat()).collect()
}

fn round_trip<N: Checkpoint>(net: &N, dir: &std::path::Path, name: &str) -> N {
    let p = dir.join(name);
    net.save(&p).unwrap();
    assert!(
        !farl_core::io::tmp_path(&p).exists(),
        "temporary file renamed away"
    );
    let back = N::load(&p).unwrap();
    assert_eq!(
        flats(net.param_stores()),
        flats(back.param_stores()),
        "{name}: values differ"
    );
    back
}

#[test]
fn every_network_round_trips_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let norm = farl_core::ObsNormalizer {
        mean: vec![0.3; 5],
        std: vec![1.5; 5],
    };
    let pi = GaussianPolicy::new(
        GaussianPolicyConfig::new(5, 2)
            .hidden(&[16, 16])
            .normalizer(norm.clone()),
        3,
    );
    let pi2 = round_trip(&pi, dir.path(), "pi.ckpt");
    assert_eq!(pi.config(), pi2.config());
    let obs = Array2::from_shape_fn((3, 5), |(r, c)| (r * 5 + c) as f32 * 0.1);
    let (mut a1, mut a2) = (Array2::zeros((3, 2)), Array2::zeros((3, 2)));
    let mut rng = farl_core::rng::rng_from_seed(0);
    pi.act_batch(obs.view(), ActMode::Mean, &mut rng, a1.view_mut())
        .unwrap();
    pi2.act_batch(obs.view(), ActMode::Mean, &mut rng, a2.view_mut())
        .unwrap();
    assert_eq!(a1, a2, "bit-identical actions after reload");

    round_trip(
        &ValueNet::new(ValueNetConfig::new(5).hidden(&[8]), 1).unwrap(),
        dir.path(),
        "v.ckpt",
    );
    round_trip(
        &QNet::new(QNetConfig::new(5, 2).hidden(&[8]), 1).unwrap(),
        dir.path(),
        "q.ckpt",
    );
    round_trip(
        &QSafeNet::new(QSafeNet::config(5, 2), 1).unwrap(),
        dir.path(),
        "qs.ckpt",
    );
    let mut dcfg = DynamicsEnsembleConfig::new(5, 2);
    dcfg.hidden = vec![8];
    dcfg.members = 2;
    round_trip(
        &DynamicsEnsemble::new(dcfg, 1).unwrap(),
        dir.path(),
        "dyn.ckpt",
    );
    let wm = WorldModel::new(
        WorldModelConfig::new(5, 2)
            .latent(16)
            .hidden(16)
            .normalizer(norm),
        2,
    )
    .unwrap();
    let wm2 = round_trip(&wm, dir.path(), "wm.ckpt");
    let acts = Array2::from_elem((3, 2), 0.2f32);
    assert_eq!(
        wm.constraint_rollout(obs.view(), acts.view(), &pi, 5, 0.9)
            .unwrap(),
        wm2.constraint_rollout(obs.view(), acts.view(), &pi2, 5, 0.9)
            .unwrap()
    );
}

#[test]
fn corrupt_truncated_foreign_and_mismatched_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("v.ckpt");
    let v = ValueNet::new(ValueNetConfig::new(4).hidden(&[8]), 1).unwrap();
    v.save(&p).unwrap();
    let good = std::fs::read(&p).unwrap();

    let bad = dir.path().join("bad.ckpt");
    let mut flipped = good.clone();
    let n = flipped.len();
    flipped[n - 10] ^= 0x40;
    std::fs::write(&bad, &flipped).unwrap();
    let e = ValueNet::load(&bad).err().unwrap().to_string();
    assert!(e.contains("checksum mismatch"), "{e}");

    std::fs::write(&bad, &good[..good.len() / 2]).unwrap();
    let e = ValueNet::load(&bad).err().unwrap().to_string();
    assert!(e.contains("corrupted or truncated"), "{e}");

    std::fs::write(&bad, b"PK\x03\x04 definitely a zip file").unwrap();
    let e = ValueNet::load(&bad).err().unwrap().to_string();
    assert!(e.contains("not a farl checkpoint"), "{e}");

    let e = QNet::load(&p).err().unwrap().to_string();
    assert!(e.contains("holds a `value-net`, expected a `q-net`"), "{e}");

    let mut other = ValueNet::new(ValueNetConfig::new(4).hidden(&[16]), 1).unwrap();
    let e = other.load_weights(&p).unwrap_err().to_string();
    assert!(
        e.contains("v.0.w") && e.contains("4x8") && e.contains("4x16"),
        "{e}"
    );

    let e = ValueNet::load(dir.path().join("missing.ckpt"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("missing.ckpt"), "{e}");
}

fn refusal<N>(r: farl_models::Result<N>) -> String {
    match r {
        Ok(_) => panic!("a crafted checkpoint was accepted"),
        Err(e) => e.to_string(),
    }
}

/// A checkpoint of `header` JSON and `values`, sealed with a correct CRC (as a crafted file
/// would be).
fn crafted(path: &std::path::Path, header_len: u64, header: &[u8], values: &[f32]) {
    let mut bytes = b"FARLCKPT".to_vec();
    bytes.extend_from_slice(&1u32.to_le_bytes());
    bytes.extend_from_slice(&header_len.to_le_bytes());
    bytes.extend_from_slice(header);
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let crc = crc32fast::hash(&bytes);
    bytes.extend_from_slice(&crc.to_le_bytes());
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn crafted_checkpoints_with_valid_checksums_are_refused_without_allocating() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.ckpt");
    let pi = GaussianPolicy::new(GaussianPolicyConfig::new(3, 1).hidden(&[4]), 0);
    pi.save(&p).unwrap();
    let real = std::fs::read(&p).unwrap();
    let hlen = u64::from_le_bytes(real[12..20].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&real[20..20 + hlen]).unwrap();
    let n_values = (real.len() - 24 - hlen) / 4;
    let zeros = vec![0.0; n_values];
    let text = |h: &serde_json::Value| serde_json::to_vec(h).unwrap();

    // A header length that overflows or points past the end.
    for len in [u64::MAX, u64::MAX - 19, 1 << 40] {
        crafted(&p, len, &text(&header), &zeros);
        let err = refusal(GaussianPolicy::load(&p));
        assert!(err.contains("exceeds the file"), "{len}: {err}");
    }
    // Shapes whose product overflows.
    let mut big = header.clone();
    big["stores"][0][0][1] = serde_json::json!(u64::MAX / 2);
    big["stores"][0][0][2] = serde_json::json!(4);
    crafted(&p, text(&big).len() as u64, &text(&big), &zeros);
    let err = refusal(GaussianPolicy::load(&p));
    assert!(err.contains("value bytes"), "{err}");
    // A config describing a network far larger than the file's values (or one whose sizes
    // overflow): refused before its layers are allocated.
    for hidden in [
        serde_json::json!([60000, 60000, 60000]),
        serde_json::json!([u64::MAX]),
    ] {
        header["config"]["hidden"] = hidden.clone();
        crafted(&p, text(&header).len() as u64, &text(&header), &zeros);
        let err = refusal(GaussianPolicy::load(&p));
        assert!(err.contains("does not build a network"), "{hidden}: {err}");
    }
    header["config"]["obs_dim"] = serde_json::json!(u64::MAX);
    header["config"]["hidden"] = serde_json::json!([4]);
    crafted(&p, text(&header).len() as u64, &text(&header), &zeros);
    let err = refusal(GaussianPolicy::load(&p));
    assert!(err.contains("obs_dim"), "{err}");
}
