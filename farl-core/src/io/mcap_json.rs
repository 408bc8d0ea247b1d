//! MCAP files with JSON-schema channels (`jsonschema` schemas, `json` messages), which Foxglove
//! Studio and the official MCAP readers open directly. Used for datasets, rollouts and training logs.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::MessageHeader;
use serde::Serialize;

use crate::dataset::DatasetError;
use crate::error::{Error, Result};
use crate::io::mcap_records::{chunk_records, file_records};
use crate::io::tmp_path;

/// Writes an MCAP file with JSON channels, atomically (temp file + rename on [`finish`](Self::finish)).
pub struct JsonMcapWriter {
    path: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    /// `Some` until the file is renamed into place; dropping earlier removes it.
    tmp: Option<PathBuf>,
    channels: HashMap<String, u16>,
    sequence: u32,
    buf: Vec<u8>,
}

fn mcap_err(path: &Path, e: mcap::McapError) -> Error {
    Error::Dataset(DatasetError::Write {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })
}

impl JsonMcapWriter {
    /// Starts `path.tmp`. `profile` is the MCAP header profile (e.g. `farl.dataset`).
    pub fn create(path: impl Into<PathBuf>, profile: &str) -> Result<Self> {
        let path = path.into();
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        let tmp = tmp_path(&path);
        let file = File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        let writer = mcap::WriteOptions::new()
            .profile(profile)
            .library(concat!("farl ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Lz4))
            .create(BufWriter::new(file))
            .map_err(|e| mcap_err(&path, e))?;
        Ok(Self {
            path,
            writer: Some(writer),
            tmp: Some(tmp),
            channels: HashMap::new(),
            sequence: 0,
            buf: Vec::with_capacity(4096),
        })
    }

    fn w(&mut self) -> &mut mcap::Writer<BufWriter<File>> {
        self.writer.as_mut().expect("writer present until finish")
    }

    /// Adds a channel whose messages follow `schema` (a JSON Schema); returns its id.
    pub fn add_channel(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema: &serde_json::Value,
    ) -> Result<u16> {
        let path = self.path.clone();
        let data = serde_json::to_vec(schema).expect("JSON value serialises");
        let sid = self
            .w()
            .add_schema(schema_name, "jsonschema", &data)
            .map_err(|e| mcap_err(&path, e))?;
        let cid = self
            .w()
            .add_channel(sid, topic, "json", &BTreeMap::new())
            .map_err(|e| mcap_err(&path, e))?;
        self.channels.insert(topic.to_string(), cid);
        Ok(cid)
    }

    /// Writes one message on a channel added before, stamped `log_time_ns`.
    pub fn write<T: Serialize>(&mut self, channel: u16, log_time_ns: u64, msg: &T) -> Result<()> {
        let path = self.path.clone();
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        serde_json::to_writer(&mut buf, msg).map_err(|e| {
            Error::Dataset(DatasetError::Write {
                path: path.clone(),
                detail: format!("message does not serialise to JSON: {e}"),
            })
        })?;
        let header = MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        self.sequence = self.sequence.wrapping_add(1);
        let r = self
            .w()
            .write_to_known_channel(&header, &buf)
            .map_err(|e| mcap_err(&path, e));
        self.buf = buf;
        r
    }

    /// Writes a metadata record (string key/values).
    pub fn write_metadata(&mut self, name: &str, entries: BTreeMap<String, String>) -> Result<()> {
        let path = self.path.clone();
        self.w()
            .write_metadata(&mcap::records::Metadata {
                name: name.to_string(),
                metadata: entries,
            })
            .map_err(|e| mcap_err(&path, e))
    }

    /// Writes the summary, syncs and renames the file into place.
    pub fn finish(mut self) -> Result<()> {
        let path = self.path.clone();
        let mut w = self.writer.take().expect("writer present until finish");
        w.finish().map_err(|e| mcap_err(&path, e))?;
        let file = w
            .into_inner()
            .into_inner()
            .map_err(|e| Error::io(&path, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(&path, e))?;
        drop(file);
        let tmp = self.tmp.take().expect("temp path present until finish");
        std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))
    }
}

impl Drop for JsonMcapWriter {
    fn drop(&mut self) {
        if let Some(tmp) = self.tmp.take() {
            self.writer.take();
            let _ = std::fs::remove_file(&tmp);
        }
    }
}

/// What reading messages has learnt so far: the channels declared, the messages read.
#[derive(Default)]
struct MessageReading {
    topics: HashMap<u16, String>,
    messages: usize,
}

/// A message read back from a JSON MCAP file.
pub struct JsonMessage<'a> {
    /// Channel topic.
    pub topic: Cow<'a, str>,
    /// Log time, ns.
    pub log_time_ns: u64,
    /// The JSON payload.
    pub data: Cow<'a, [u8]>,
}

/// A whole MCAP file in memory, validated at both ends before anything is parsed.
pub struct McapFile {
    path: PathBuf,
    bytes: Vec<u8>,
}

const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// The largest decompressed chunk a file may declare (farl writes chunks of about 1 MiB).
pub const MAX_CHUNK_BYTES: u64 = 1 << 30;
/// The most a chunk may declare to inflate by when decompressed.
pub const MAX_INFLATION: u64 = 1024;

impl McapFile {
    /// Reads a file and checks that it is a complete MCAP file: a foreign file and a truncated file
    /// are different, clearly named errors.
    pub fn open(path: impl Into<PathBuf>) -> Result<Self> {
        let path = path.into();
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        Self::from_bytes(path, bytes)
    }

    /// As [`McapFile::open`], for bytes already in memory; `origin` names them in errors.
    pub fn from_bytes(origin: impl Into<PathBuf>, bytes: Vec<u8>) -> Result<Self> {
        let path = origin.into();
        if !bytes.starts_with(MAGIC) {
            return Err(DatasetError::NotMcap { path }.into());
        }
        if bytes.len() < 2 * MAGIC.len() + 29 || !bytes.ends_with(MAGIC) {
            return Err(DatasetError::Truncated {
                path,
                detail: format!(
                    "{} bytes, no MCAP end magic (the writer did not finish)",
                    bytes.len()
                ),
            }
            .into());
        }
        let file = Self { path, bytes };
        file.verify_crcs()?;
        Ok(file)
    }

    /// Checks the data-section and summary-section CRCs before anything is decoded, so that a
    /// corrupted length field can never make the decoder allocate absurd buffers (it aborts the
    /// process) and flipped payload bytes never pass as data.
    fn verify_crcs(&self) -> Result<()> {
        const FOOTER_RECORD: usize = 1 + 8 + 8 + 8 + 4;
        const DATA_END_RECORD: usize = 1 + 8 + 4;
        let b = &self.bytes;
        let footer = b.len() - MAGIC.len() - FOOTER_RECORD;
        let u64_at = |o: usize| u64::from_le_bytes(b[o..o + 8].try_into().expect("8 bytes"));
        let u32_at = |o: usize| u32::from_le_bytes(b[o..o + 4].try_into().expect("4 bytes"));
        if b[footer] != 0x02 {
            return Err(self.corrupt("footer record not found before the end magic"));
        }
        let summary_start = u64_at(footer + 9) as usize;
        let summary_crc = u32_at(footer + 25);
        let data_end_limit = if summary_start == 0 {
            footer
        } else {
            summary_start
        };
        if data_end_limit < MAGIC.len() + DATA_END_RECORD || data_end_limit > footer {
            return Err(self.corrupt(format!(
                "footer points to summary at {summary_start}, outside the file"
            )));
        }
        if summary_start != 0 && summary_crc != 0 {
            let actual = crc32fast::hash(&b[summary_start..footer + 25]);
            if actual != summary_crc {
                return Err(self.corrupt("summary section CRC mismatch"));
            }
        }
        let data_end = data_end_limit - DATA_END_RECORD;
        if b[data_end] != 0x0F || u64_at(data_end + 1) != 4 {
            return Err(self.corrupt("data end record not found where the footer says"));
        }
        let data_crc = u32_at(data_end + 9);
        if data_crc != 0 && crc32fast::hash(&b[..data_end]) != data_crc {
            return Err(self.corrupt("data section CRC mismatch"));
        }
        Ok(())
    }

    /// The path it was read from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn corrupt(&self, detail: impl Into<String>) -> Error {
        DatasetError::Corrupt {
            path: self.path.clone(),
            detail: detail.into(),
        }
        .into()
    }

    /// The profile string of the MCAP header.
    pub fn profile(&self) -> Result<String> {
        match file_records(&self.bytes).next() {
            Some(Ok(mcap::records::Record::Header(h))) => Ok(h.profile),
            Some(Ok(_)) => Err(self.corrupt("first record is not a header")),
            Some(Err(e)) => Err(self.corrupt(e)),
            None => Err(self.corrupt("no header record")),
        }
    }

    /// The metadata record called `name`, if present (the first, by a scan of the file's
    /// records: the summary's index is not trusted with offsets).
    pub fn metadata(&self, name: &str) -> Result<Option<BTreeMap<String, String>>> {
        for record in file_records(&self.bytes) {
            match record.map_err(|e| self.corrupt(format!("metadata `{name}`: {e}")))? {
                mcap::records::Record::Metadata(m) if m.name == name => {
                    return Ok(Some(m.metadata))
                }
                _ => {}
            }
        }
        Ok(None)
    }

    /// Calls `f` on every message in file order, with chunk CRCs checked. Chunks are
    /// decompressed here, bounded by their declared size, and every length inside a record is
    /// bounded by the record (see `io/mcap_records.rs`), so a crafted length is an error,
    /// never an allocation.
    pub fn for_each_message(&self, mut f: impl FnMut(JsonMessage<'_>) -> Result<()>) -> Result<()> {
        let mut reading = MessageReading::default();
        for record in file_records(&self.bytes) {
            match record.map_err(|e| self.corrupt(e))? {
                mcap::records::Record::Chunk { header, data } => {
                    let content = self.decompress(&header, &data)?;
                    for inner in chunk_records(&content) {
                        let inner = inner.map_err(|e| self.corrupt(format!("chunk: {e}")))?;
                        self.visit(inner, &mut reading, &mut f)?;
                    }
                }
                other => self.visit(other, &mut reading, &mut f)?,
            }
        }
        Ok(())
    }

    fn visit(
        &self,
        record: mcap::records::Record<'_>,
        reading: &mut MessageReading,
        f: &mut impl FnMut(JsonMessage<'_>) -> Result<()>,
    ) -> Result<()> {
        use mcap::records::Record;
        match record {
            Record::Channel(c) => {
                reading.topics.insert(c.id, c.topic);
            }
            Record::Message { header, data } => {
                let i = reading.messages;
                let topic = reading.topics.get(&header.channel_id).ok_or_else(|| {
                    self.corrupt(format!(
                        "message {i} is on channel {}, never declared",
                        header.channel_id
                    ))
                })?;
                f(JsonMessage {
                    topic: Cow::Borrowed(topic.as_str()),
                    log_time_ns: header.log_time,
                    data,
                })?;
                reading.messages += 1;
            }
            _ => {}
        }
        Ok(())
    }

    /// A chunk's records: checked for a supported compression and a plausible declared size
    /// before anything is allocated, then decompressed and checked against size and CRC.
    fn decompress<'c>(
        &self,
        header: &mcap::records::ChunkHeader,
        data: &'c [u8],
    ) -> Result<Cow<'c, [u8]>> {
        let bound = (data.len() as u64)
            .saturating_mul(MAX_INFLATION)
            .saturating_add(4096)
            .min(MAX_CHUNK_BYTES);
        if header.uncompressed_size > bound {
            return Err(self.corrupt(format!(
                "a chunk of {} bytes claims to hold {} bytes",
                data.len(),
                header.uncompressed_size
            )));
        }
        let size = header.uncompressed_size as usize;
        let content: Cow<'c, [u8]> = match header.compression.as_str() {
            "" => Cow::Borrowed(data),
            "lz4" => {
                let decoder =
                    lz4::Decoder::new(data).map_err(|e| self.corrupt(format!("lz4 chunk: {e}")))?;
                Cow::Owned(self.read_bounded(decoder, size, "lz4")?)
            }
            "zstd" => {
                let decoder = zstd::stream::read::Decoder::with_buffer(data)
                    .map_err(|e| self.corrupt(format!("zstd chunk: {e}")))?;
                Cow::Owned(self.read_bounded(decoder, size, "zstd")?)
            }
            other => {
                return Err(DatasetError::Unsupported {
                    path: self.path.clone(),
                    detail: format!(
                        "chunk compression `{other}` (farl reads lz4, zstd and uncompressed chunks)"
                    ),
                }
                .into())
            }
        };
        if content.len() != size {
            return Err(self.corrupt(format!(
                "a chunk holds {} bytes, its header says {size}",
                content.len()
            )));
        }
        if header.uncompressed_crc != 0 && crc32fast::hash(&content) != header.uncompressed_crc {
            return Err(self.corrupt("chunk CRC mismatch"));
        }
        Ok(content)
    }

    /// Reads at most one byte past `size` from a decoder (enough to tell a longer chunk).
    fn read_bounded(
        &self,
        decoder: impl std::io::Read,
        size: usize,
        codec: &str,
    ) -> Result<Vec<u8>> {
        use std::io::Read;
        let mut out = Vec::with_capacity(size);
        decoder
            .take(size as u64 + 1)
            .read_to_end(&mut out)
            .map_err(|e| self.corrupt(format!("{codec} chunk: {e}")))?;
        Ok(out)
    }
}
