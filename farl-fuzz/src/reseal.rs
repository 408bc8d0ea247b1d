//! Recomputes the checksums of a mutated file, so that a fuzz input reaches the code behind the
//! checksum test. Inputs whose structure is too broken to locate the checksums come back as
//! they are.

/// A checkpoint with its trailing CRC-32 recomputed over everything before it.
pub fn checkpoint(bytes: &[u8]) -> Vec<u8> {
    let mut out = bytes.to_vec();
    if out.len() >= 4 {
        let body = out.len() - 4;
        let crc = crc32fast::hash(&out[..body]);
        out[body..].copy_from_slice(&crc.to_le_bytes());
    }
    out
}

const MAGIC_LEN: usize = 8;
const OP_CHUNK: u8 = 0x06;
const OP_DATA_END: u8 = 0x0F;
const OP_FOOTER: u8 = 0x02;
const FOOTER_RECORD: usize = 1 + 8 + 8 + 8 + 4;

/// An MCAP file with its chunks' CRCs cleared (0: not checked) and its data-section and
/// summary-section CRCs recomputed.
pub fn mcap(bytes: &[u8]) -> Vec<u8> {
    let mut out = bytes.to_vec();
    let _ = reseal_mcap(&mut out);
    out
}

fn u64_at(b: &[u8], at: usize) -> Option<u64> {
    Some(u64::from_le_bytes(
        b.get(at..at.checked_add(8)?)?.try_into().ok()?,
    ))
}

fn reseal_mcap(b: &mut [u8]) -> Option<()> {
    // Walk the data section's records up to the data end record.
    let mut at = MAGIC_LEN;
    let data_end = loop {
        let op = *b.get(at)?;
        let len = usize::try_from(u64_at(b, at + 1)?).ok()?;
        let body = at + 9;
        let next = body.checked_add(len)?;
        if next > b.len() {
            return None;
        }
        if op == OP_DATA_END {
            break at;
        }
        // Chunk body: start time, end time, uncompressed size (u64 each), then its CRC.
        if op == OP_CHUNK && len >= 28 {
            b[body + 24..body + 28].fill(0);
        }
        at = next;
    };
    if b.get(data_end + 9..data_end + 13).is_some() {
        let crc = crc32fast::hash(&b[..data_end]);
        b[data_end + 9..data_end + 13].copy_from_slice(&crc.to_le_bytes());
    }
    let footer = b.len().checked_sub(MAGIC_LEN + FOOTER_RECORD)?;
    if b[footer] != OP_FOOTER {
        return None;
    }
    let summary_start = usize::try_from(u64_at(b, footer + 9)?).ok()?;
    if summary_start != 0 && summary_start <= footer + 25 {
        let crc = crc32fast::hash(&b[summary_start..footer + 25]);
        b[footer + 25..footer + 29].copy_from_slice(&crc.to_le_bytes());
    }
    Some(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn resealing_a_valid_file_keeps_it_loading_and_a_flipped_one_passes_the_crc() {
        let d = crate::seeds::tiny_dataset();
        let bytes = crate::seeds::dataset_bytes(&d, None);
        let sealed = super::mcap(&bytes);
        assert_eq!(farl_core::Dataset::from_mcap_bytes("x", sealed).unwrap(), d);
        // A flipped byte in a message payload: refused by its CRC, but once resealed it is
        // refused (or read) by the decoder behind it.
        let mut flipped = bytes.clone();
        let pos = flipped
            .windows(12)
            .position(|w| w == b"\"reward\":0.5")
            .expect("an uncompressed payload");
        flipped[pos + 1] = b'X';
        let raw = farl_core::Dataset::from_mcap_bytes("x", flipped.clone()).unwrap_err();
        assert!(raw.to_string().contains("CRC"), "{raw}");
        let sealed = farl_core::Dataset::from_mcap_bytes("x", super::mcap(&flipped)).unwrap_err();
        assert!(!sealed.to_string().contains("CRC"), "{sealed}");
    }
}
