//! One-file checkpoints of farl-models networks, used for the pre-trained artifacts: a magic line,
//! a JSON header (network kind, its config, the parameter layout), the parameters as little-endian
//! f32 and a CRC-32 of everything before it. Written via temp file + rename; loading refuses a
//! wrong kind, a shape mismatch, truncation and corruption with a message naming the file.
//!
//! This is a local adapter: farl-models did not yet export checkpoints when this was written.

use std::path::Path;

use farl_core::io::write_atomic;
use farl_core::{Error, Result};
use farl_models::nn::ParamStore;
use farl_models::{GaussianPolicy, GaussianPolicyConfig, ValueNet, ValueNetConfig};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

const MAGIC: &[u8] = b"FARLCKPT1\n";

#[derive(Serialize, Deserialize)]
struct Header<C> {
    kind: String,
    config: C,
    layout: Vec<(String, usize, usize)>,
}

fn corrupt(path: &Path, detail: impl Into<String>) -> Error {
    Error::Dataset(farl_core::dataset::DatasetError::Corrupt {
        path: path.to_path_buf(),
        detail: detail.into(),
    })
}

/// Writes `store` with its network `kind` and `config`.
pub fn save_store<C: Serialize>(
    kind: &str,
    config: &C,
    store: &ParamStore,
    path: &Path,
) -> Result<()> {
    let header = Header {
        kind: kind.to_string(),
        config,
        layout: store.layout(),
    };
    let h = serde_json::to_vec(&header).expect("header serialises");
    let mut bytes = Vec::with_capacity(MAGIC.len() + 8 + h.len() + store.num_scalars() * 4 + 4);
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&(h.len() as u64).to_le_bytes());
    bytes.extend_from_slice(&h);
    for v in store.flat() {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let crc = crc32fast::hash(&bytes);
    bytes.extend_from_slice(&crc.to_le_bytes());
    write_atomic(path, &bytes)
}

/// Reads a checkpoint of network `kind`: its config and a function that fills a store built from it.
pub fn load_store<C: DeserializeOwned>(kind: &str, path: &Path) -> Result<(C, Loaded)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if !bytes.starts_with(MAGIC) {
        return Err(corrupt(path, "not a farl checkpoint (bad magic)"));
    }
    if bytes.len() < MAGIC.len() + 12 {
        return Err(corrupt(path, "truncated"));
    }
    let (body, crc) = bytes.split_at(bytes.len() - 4);
    if crc32fast::hash(body) != u32::from_le_bytes(crc.try_into().expect("4 bytes")) {
        return Err(corrupt(path, "checksum mismatch (truncated or corrupted)"));
    }
    let mut at = MAGIC.len();
    let hlen = u64::from_le_bytes(body[at..at + 8].try_into().expect("8 bytes")) as usize;
    at += 8;
    let h = body
        .get(at..at + hlen)
        .ok_or_else(|| corrupt(path, "header runs past the end"))?;
    let header: Header<C> =
        serde_json::from_slice(h).map_err(|e| corrupt(path, format!("header: {e}")))?;
    if header.kind != kind {
        return Err(corrupt(
            path,
            format!("holds a `{}`, expected a `{kind}`", header.kind),
        ));
    }
    at += hlen;
    let values: Vec<f32> = body[at..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect();
    Ok((
        header.config,
        Loaded {
            path: path.to_path_buf(),
            layout: header.layout,
            values,
        },
    ))
}

/// Parameters read from a checkpoint, to be copied into a freshly built network.
pub struct Loaded {
    path: std::path::PathBuf,
    layout: Vec<(String, usize, usize)>,
    values: Vec<f32>,
}

impl Loaded {
    /// Copies the values into `store`, which must have exactly the saved layout.
    pub fn fill(&self, store: &mut ParamStore) -> Result<()> {
        if store.layout() != self.layout {
            return Err(corrupt(
                &self.path,
                "parameter layout differs from the network its config builds",
            ));
        }
        let ids: Vec<_> = store.ids().collect();
        let mut at = 0;
        for id in ids {
            let (r, c) = store.shape(id);
            let n = r * c;
            let v = self
                .values
                .get(at..at + n)
                .ok_or_else(|| corrupt(&self.path, "fewer parameter values than the layout"))?;
            store.set_values(id, v)?;
            at += n;
        }
        if at != self.values.len() {
            return Err(corrupt(&self.path, "more parameter values than the layout"));
        }
        Ok(())
    }
}

/// Saves a Gaussian policy.
pub fn save_policy(p: &GaussianPolicy, path: &Path) -> Result<()> {
    save_store("gaussian-policy", p.config(), p.store(), path)
}

/// Loads a Gaussian policy.
pub fn load_policy(path: &Path) -> Result<GaussianPolicy> {
    let (cfg, loaded) = load_store::<GaussianPolicyConfig>("gaussian-policy", path)?;
    let mut p = GaussianPolicy::try_new(cfg, 0)?;
    loaded.fill(p.store_mut())?;
    Ok(p)
}

/// Saves a value net.
pub fn save_value(v: &ValueNet, path: &Path) -> Result<()> {
    save_store("value-net", v.config(), v.store(), path)
}

/// Loads a value net.
pub fn load_value(path: &Path) -> Result<ValueNet> {
    let (cfg, loaded) = load_store::<ValueNetConfig>("value-net", path)?;
    let mut v = ValueNet::new(cfg, 0)?;
    loaded.fill(v.store_mut())?;
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use farl_core::{ActMode, Policy};
    use ndarray::Array2;

    #[test]
    fn round_trip_is_exact_and_corruption_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = GaussianPolicy::new(GaussianPolicyConfig::new(3, 2).hidden(&[8]), 5);
        let path = dir.path().join("pi.ckpt");
        save_policy(&p, &path).unwrap();
        let q = load_policy(&path).unwrap();
        assert_eq!(p.store().flat(), q.store().flat());
        let obs = Array2::from_elem((2, 3), 0.3f32);
        let (mut a, mut b) = (Array2::zeros((2, 2)), Array2::zeros((2, 2)));
        let mut rng = farl_core::rng::rng_from_seed(0);
        p.act_batch(obs.view(), ActMode::Mean, &mut rng, a.view_mut())
            .unwrap();
        q.act_batch(obs.view(), ActMode::Mean, &mut rng, b.view_mut())
            .unwrap();
        assert_eq!(a, b);

        let err = load_value(&path).err().unwrap().to_string();
        assert!(err.contains("expected a `value-net`"), "{err}");
        let mut bytes = std::fs::read(&path).unwrap();
        let k = bytes.len() / 2;
        bytes[k] ^= 0x40;
        std::fs::write(&path, &bytes).unwrap();
        let err = load_policy(&path).err().unwrap().to_string();
        assert!(err.contains("checksum"), "{err}");
        std::fs::write(&path, &bytes[..k]).unwrap();
        assert!(load_policy(&path).is_err());
    }
}
