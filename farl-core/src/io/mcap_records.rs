//! MCAP records read with every length bounded by the bytes that hold it.
//!
//! The `mcap` crate's record parser trusts the length prefixes inside a record body (it
//! reserves a string's declared length before reading it), so a crafted file can make it ask
//! for gigabytes. Here each record is located by its own length, checked against the bytes
//! around it, and the string, byte and map lengths inside the records farl reads are checked
//! against the record's body before the crate parses it. Record kinds farl does not read are
//! skipped unparsed.

use mcap::records::Record;

/// Opcodes of the records farl parses.
mod op {
    pub const HEADER: u8 = 0x01;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const METADATA: u8 = 0x0C;
}

const MAGIC_LEN: usize = 8;
const RECORD_PREFIX: usize = 1 + 8;

/// The records of the data and summary sections of a whole file (between its magics).
pub(crate) fn file_records(bytes: &[u8]) -> Records<'_> {
    let end = bytes.len().saturating_sub(MAGIC_LEN);
    Records {
        bytes: &bytes[..end.max(MAGIC_LEN.min(bytes.len()))],
        at: MAGIC_LEN.min(bytes.len()),
    }
}

/// The records of a chunk's decompressed content.
pub(crate) fn chunk_records(content: &[u8]) -> Records<'_> {
    Records {
        bytes: content,
        at: 0,
    }
}

/// An iterator over the records farl reads, parsed once their inner lengths are checked;
/// the first malformed record ends it with an error.
pub(crate) struct Records<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Iterator for Records<'a> {
    type Item = Result<Record<'a>, String>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if self.at >= self.bytes.len() {
                return None;
            }
            let (opcode, body) = match self.next_raw() {
                Ok(r) => r,
                Err(e) => {
                    self.at = self.bytes.len();
                    return Some(Err(e));
                }
            };
            if ![
                op::HEADER,
                op::CHANNEL,
                op::MESSAGE,
                op::CHUNK,
                op::METADATA,
            ]
            .contains(&opcode)
            {
                continue;
            }
            let parsed = check_lengths(opcode, body).and_then(|()| {
                mcap::parse_record(opcode, body).map_err(|e| format!("record 0x{opcode:02x}: {e}"))
            });
            if parsed.is_err() {
                self.at = self.bytes.len();
            }
            return Some(parsed);
        }
    }
}

impl<'a> Records<'a> {
    /// The next record's opcode and body, its length checked against the bytes left.
    fn next_raw(&mut self) -> Result<(u8, &'a [u8]), String> {
        let rest = &self.bytes[self.at..];
        if rest.len() < RECORD_PREFIX {
            return Err(format!("{} stray bytes at offset {}", rest.len(), self.at));
        }
        let opcode = rest[0];
        let len = u64::from_le_bytes(rest[1..9].try_into().expect("8 bytes"));
        let body_len = usize::try_from(len)
            .ok()
            .filter(|&n| n <= rest.len() - RECORD_PREFIX)
            .ok_or_else(|| {
                format!(
                    "record 0x{opcode:02x} at offset {} claims {len} bytes, {} remain",
                    self.at,
                    rest.len() - RECORD_PREFIX
                )
            })?;
        self.at += RECORD_PREFIX + body_len;
        Ok((opcode, &rest[RECORD_PREFIX..RECORD_PREFIX + body_len]))
    }
}

/// A read position in a record body; every length read is checked against what remains.
struct Body<'a> {
    bytes: &'a [u8],
    at: usize,
    opcode: u8,
}

impl Body<'_> {
    fn fixed(&mut self, n: usize) -> Result<(), String> {
        if self.bytes.len() - self.at < n {
            return Err(format!("record 0x{:02x} is too short", self.opcode));
        }
        self.at += n;
        Ok(())
    }

    /// A `u32`-length-prefixed string, byte array or map: its length must fit the body.
    fn prefixed(&mut self) -> Result<std::ops::Range<usize>, String> {
        let start = self.at;
        self.fixed(4)?;
        let n = u32::from_le_bytes(self.bytes[start..start + 4].try_into().expect("4 bytes"));
        let n = n as usize;
        if self.bytes.len() - self.at < n {
            return Err(format!(
                "record 0x{:02x} declares a field of {n} bytes, {} remain",
                self.opcode,
                self.bytes.len() - self.at
            ));
        }
        self.at += n;
        Ok(self.at - n..self.at)
    }

    /// A map of string keys to string values, every string inside it bounded too.
    fn string_map(&mut self) -> Result<(), String> {
        let range = self.prefixed()?;
        let mut inner = Body {
            bytes: &self.bytes[range],
            at: 0,
            opcode: self.opcode,
        };
        while inner.at < inner.bytes.len() {
            inner.prefixed()?;
            inner.prefixed()?;
        }
        Ok(())
    }
}

/// Checks the inner lengths of a record of a kind farl parses.
fn check_lengths(opcode: u8, bytes: &[u8]) -> Result<(), String> {
    let mut b = Body {
        bytes,
        at: 0,
        opcode,
    };
    match opcode {
        op::HEADER => {
            b.prefixed()?;
            b.prefixed()?;
        }
        op::CHANNEL => {
            b.fixed(2 + 2)?;
            b.prefixed()?;
            b.prefixed()?;
            b.string_map()?;
        }
        op::MESSAGE => b.fixed(2 + 4 + 8 + 8)?,
        op::CHUNK => {
            b.fixed(8 + 8 + 8 + 4)?;
            b.prefixed()?;
            let start = b.at;
            b.fixed(8)?;
            let n = u64::from_le_bytes(bytes[start..start + 8].try_into().expect("8 bytes"));
            if n > (bytes.len() - b.at) as u64 {
                return Err(format!(
                    "a chunk declares {n} bytes of records, {} remain",
                    bytes.len() - b.at
                ));
            }
        }
        op::METADATA => {
            b.prefixed()?;
            b.string_map()?;
        }
        _ => {}
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(opcode: u8, body: &[u8]) -> Vec<u8> {
        let mut r = vec![opcode];
        r.extend_from_slice(&(body.len() as u64).to_le_bytes());
        r.extend_from_slice(body);
        r
    }

    fn string(s: &[u8]) -> Vec<u8> {
        let mut out = (s.len() as u32).to_le_bytes().to_vec();
        out.extend_from_slice(s);
        out
    }

    #[test]
    fn lengths_past_their_record_are_errors_before_parsing() {
        // A metadata record whose name claims 4 GB.
        let mut body = u32::MAX.to_le_bytes().to_vec();
        body.extend_from_slice(b"name");
        let bytes = record(op::METADATA, &body);
        let err = chunk_records(&bytes).next().unwrap().unwrap_err();
        assert!(err.contains("4294967295 bytes"), "{err}");
        // A map entry longer than its map.
        let mut map = string(b"k");
        map.extend_from_slice(&1000u32.to_le_bytes());
        let mut body = string(b"farl.dataset");
        body.extend_from_slice(&string(&map));
        let bytes = record(op::METADATA, &body);
        assert!(chunk_records(&bytes).next().unwrap().is_err());
        // A record longer than the bytes left.
        let mut bytes = record(op::HEADER, &[string(b"p"), string(b"l")].concat());
        bytes[1] = 0xFF;
        let err = chunk_records(&bytes).next().unwrap().unwrap_err();
        assert!(err.contains("claims"), "{err}");
    }

    #[test]
    fn well_formed_records_parse_and_other_kinds_are_skipped() {
        let mut map = string(b"k");
        map.extend_from_slice(&string(b"v"));
        let mut meta = string(b"m");
        meta.extend_from_slice(&string(&map));
        let bytes = [
            record(0x0F, &[0; 4]),
            record(
                op::HEADER,
                &[string(b"farl.dataset"), string(b"lib")].concat(),
            ),
            record(op::METADATA, &meta),
        ]
        .concat();
        let got: Vec<_> = chunk_records(&bytes).collect::<Result<_, _>>().unwrap();
        assert_eq!(got.len(), 2);
        assert!(matches!(&got[0], Record::Header(h) if h.profile == "farl.dataset"));
        assert!(matches!(&got[1], Record::Metadata(m) if m.metadata["k"] == "v"));
    }
}
