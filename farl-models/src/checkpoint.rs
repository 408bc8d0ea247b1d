//! One-file checkpoints for every network: a JSON header (kind, config, parameter names and
//! shapes) followed by the raw f32 values and a CRC-32, written to `path.tmp` and renamed.
//!
//! Layout (little-endian): `b"FARLCKPT"`, format version `u32`, header length `u64`, header JSON,
//! values `f32 × Σ rows·cols` in header order, CRC-32 `u32` of everything before it. Loading checks
//! the magic, version, CRC, kind and every shape, and names what does not match. Optimiser state
//! is not saved (checkpoints hold models, not training runs).

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::nets::{DynamicsEnsemble, DynamicsEnsembleConfig, GaussianPolicy, GaussianPolicyConfig};
use crate::nets::{QNet, QNetConfig, QSafeNet, ValueNet, ValueNetConfig};
use crate::nn::ParamStore;
use crate::world_model::{WorldModel, WorldModelConfig};

const MAGIC: &[u8; 8] = b"FARLCKPT";
const VERSION: u32 = 1;

#[derive(Serialize, Deserialize)]
struct Header {
    kind: String,
    config: serde_json::Value,
    /// Per store: (name, rows, cols) of every parameter.
    stores: Vec<Vec<(String, usize, usize)>>,
}

/// A network that can be saved to and restored from one file.
pub trait Checkpoint: Sized {
    /// Kind tag stored in the header (`gaussian-policy`, `world-model`, ...).
    const KIND: &'static str;
    /// The config that rebuilds the network's structure.
    type Config: Serialize + DeserializeOwned;

    /// The config to store.
    fn checkpoint_config(&self) -> &Self::Config;
    /// Builds a network of this structure (weights are overwritten right after).
    fn from_checkpoint_config(cfg: Self::Config) -> Result<Self>;
    /// Parameter stores in a fixed order.
    fn param_stores(&self) -> Vec<&ParamStore>;
    /// The same stores, mutably.
    fn param_stores_mut(&mut self) -> Vec<&mut ParamStore>;

    /// Writes the checkpoint atomically.
    fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let stores = self.param_stores();
        let header = Header {
            kind: Self::KIND.to_string(),
            config: serde_json::to_value(self.checkpoint_config())
                .map_err(|e| ckpt_err(path, format!("config: {e}")))?,
            stores: stores.iter().map(|s| s.layout()).collect(),
        };
        let hjson =
            serde_json::to_vec(&header).map_err(|e| ckpt_err(path, format!("header: {e}")))?;
        let mut bytes = Vec::with_capacity(
            32 + hjson.len() + 4 * stores.iter().map(|s| s.num_scalars()).sum::<usize>(),
        );
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&VERSION.to_le_bytes());
        bytes.extend_from_slice(&(hjson.len() as u64).to_le_bytes());
        bytes.extend_from_slice(&hjson);
        for s in &stores {
            for v in s.flat() {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        let crc = crc32fast::hash(&bytes);
        bytes.extend_from_slice(&crc.to_le_bytes());
        farl_core::io::write_atomic(path, &bytes)
            .map_err(|e| ckpt_err(path, format!("write failed: {e}")))
    }

    /// Rebuilds a network from a checkpoint (structure from its header).
    fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        Self::from_bytes(&read_file(path)?, path)
    }

    /// As [`Checkpoint::load`], for a file's bytes already in memory; `origin` names them in
    /// errors.
    fn from_bytes(bytes: &[u8], origin: &Path) -> Result<Self> {
        let path = origin;
        let (header, values) = parse_checked::<Self>(bytes, path)?;
        let cfg: Self::Config = serde_json::from_value(header.config.clone()).map_err(|e| {
            ckpt_err(
                path,
                format!("config does not parse as {}: {e}", Self::KIND),
            )
        })?;
        // The stored config may describe any network; it is built only within the values
        // the file holds, so a crafted one cannot make the process allocate without bound.
        let mut net = crate::nn::params::with_scalar_budget(values.len(), || {
            Self::from_checkpoint_config(cfg)
        })
        .map_err(|e| ckpt_err(path, format!("config does not build a network: {e}")))?;
        fill(&mut net, path, &header, &values)?;
        Ok(net)
    }

    /// Loads weights into this network; fails if the checkpoint's shapes differ from its own.
    fn load_weights(&mut self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let (header, values) = parse_checked::<Self>(&read_file(path)?, path)?;
        fill(self, path, &header, &values)
    }
}

fn ckpt_err(path: &Path, reason: impl Into<String>) -> ModelError {
    ModelError::Checkpoint {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn parse_checked<N: Checkpoint>(bytes: &[u8], path: &Path) -> Result<(Header, Vec<f32>)> {
    if bytes.len() < 8 + 4 + 8 + 4 || &bytes[..8] != MAGIC {
        return Err(ckpt_err(path, "not a farl checkpoint (bad magic)"));
    }
    let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if version != VERSION {
        return Err(ckpt_err(
            path,
            format!("format version {version}, this build reads {VERSION}"),
        ));
    }
    let (body, crc_bytes) = bytes.split_at(bytes.len() - 4);
    let crc = u32::from_le_bytes(crc_bytes.try_into().expect("4 bytes"));
    if crc32fast::hash(body) != crc {
        return Err(ckpt_err(
            path,
            "checksum mismatch: the file is corrupted or truncated",
        ));
    }
    let hlen = u64::from_le_bytes(body[12..20].try_into().expect("8 bytes"));
    let header_end = usize::try_from(hlen)
        .ok()
        .and_then(|h| h.checked_add(20))
        .filter(|&end| end <= body.len())
        .ok_or_else(|| ckpt_err(path, format!("header length {hlen} exceeds the file")))?;
    let header: Header = serde_json::from_slice(&body[20..header_end])
        .map_err(|e| ckpt_err(path, format!("header: {e}")))?;
    if header.kind != N::KIND {
        return Err(ckpt_err(
            path,
            format!("holds a `{}`, expected a `{}`", header.kind, N::KIND),
        ));
    }
    let data = &body[header_end..];
    let expected = header
        .stores
        .iter()
        .flatten()
        .try_fold(0usize, |n, (_, r, c)| r.checked_mul(*c)?.checked_add(n))
        .and_then(|n| n.checked_mul(4));
    if expected != Some(data.len()) {
        let described = expected.map_or("more than fit in memory".into(), |b| b.to_string());
        return Err(ckpt_err(
            path,
            format!(
                "{} value bytes, the header describes {described}",
                data.len()
            ),
        ));
    }
    let values = data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
        .collect();
    Ok((header, values))
}

fn fill<N: Checkpoint>(net: &mut N, path: &Path, header: &Header, values: &[f32]) -> Result<()> {
    let mut stores = net.param_stores_mut();
    if stores.len() != header.stores.len() {
        return Err(ckpt_err(
            path,
            format!(
                "{} parameter stores, the network has {}",
                header.stores.len(),
                stores.len()
            ),
        ));
    }
    for (si, (store, layout)) in stores.iter().zip(&header.stores).enumerate() {
        let own = store.layout();
        if own.len() != layout.len() {
            return Err(ckpt_err(
                path,
                format!(
                    "store {si}: {} parameters, the network has {}",
                    layout.len(),
                    own.len()
                ),
            ));
        }
        for ((n, r, c), (on, or, oc)) in layout.iter().zip(&own) {
            if n != on || r != or || c != oc {
                return Err(ckpt_err(
                    path,
                    format!("parameter `{n}` is {r}x{c}, the network's `{on}` is {or}x{oc}"),
                ));
            }
        }
    }
    let mut off = 0;
    for store in stores.iter_mut() {
        for id in store.ids().collect::<Vec<_>>() {
            let (r, c) = store.shape(id);
            store.set_values(id, &values[off..off + r * c])?;
            off += r * c;
        }
    }
    Ok(())
}

macro_rules! single_store_checkpoint {
    ($ty:ty, $cfg:ty, $kind:literal, |$c:ident| $build:expr) => {
        impl Checkpoint for $ty {
            const KIND: &'static str = $kind;
            type Config = $cfg;
            fn checkpoint_config(&self) -> &$cfg {
                self.config()
            }
            fn from_checkpoint_config($c: $cfg) -> Result<Self> {
                $build
            }
            fn param_stores(&self) -> Vec<&ParamStore> {
                vec![self.store()]
            }
            fn param_stores_mut(&mut self) -> Vec<&mut ParamStore> {
                vec![self.store_mut()]
            }
        }
    };
}

single_store_checkpoint!(
    GaussianPolicy,
    GaussianPolicyConfig,
    "gaussian-policy",
    |c| GaussianPolicy::try_new(c, 0)
);
single_store_checkpoint!(ValueNet, ValueNetConfig, "value-net", |c| ValueNet::new(
    c, 0
));
single_store_checkpoint!(QNet, QNetConfig, "q-net", |c| QNet::new(c, 0));
single_store_checkpoint!(
    DynamicsEnsemble,
    DynamicsEnsembleConfig,
    "dynamics-ensemble",
    |c| DynamicsEnsemble::new(c, 0)
);

impl Checkpoint for QSafeNet {
    const KIND: &'static str = "q-safe";
    type Config = QNetConfig;
    fn checkpoint_config(&self) -> &QNetConfig {
        self.q.config()
    }
    fn from_checkpoint_config(c: QNetConfig) -> Result<Self> {
        QSafeNet::new(c, 0)
    }
    fn param_stores(&self) -> Vec<&ParamStore> {
        vec![self.q.store()]
    }
    fn param_stores_mut(&mut self) -> Vec<&mut ParamStore> {
        vec![self.q.store_mut()]
    }
}

impl Checkpoint for WorldModel {
    const KIND: &'static str = "world-model";
    type Config = WorldModelConfig;
    fn checkpoint_config(&self) -> &WorldModelConfig {
        self.config()
    }
    fn from_checkpoint_config(c: WorldModelConfig) -> Result<Self> {
        WorldModel::new(c, 0)
    }
    fn param_stores(&self) -> Vec<&ParamStore> {
        vec![self.store(), self.target_store()]
    }
    fn param_stores_mut(&mut self) -> Vec<&mut ParamStore> {
        let (a, b) = self.stores_mut();
        vec![a, b]
    }
}
