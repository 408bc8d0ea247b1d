//! Little-endian field access at fixed byte offsets. Every codec in this folder goes through these
//! helpers so that a field's offset is written exactly once, next to its name.

use super::CodecError;

pub(crate) fn put_u8(buf: &mut [u8], off: usize, v: u8) {
    buf[off] = v;
}
pub(crate) fn put_u16(buf: &mut [u8], off: usize, v: u16) {
    buf[off..off + 2].copy_from_slice(&v.to_le_bytes());
}
pub(crate) fn put_u32(buf: &mut [u8], off: usize, v: u32) {
    buf[off..off + 4].copy_from_slice(&v.to_le_bytes());
}
pub(crate) fn put_u64(buf: &mut [u8], off: usize, v: u64) {
    buf[off..off + 8].copy_from_slice(&v.to_le_bytes());
}
pub(crate) fn put_f64(buf: &mut [u8], off: usize, v: f64) {
    buf[off..off + 8].copy_from_slice(&v.to_le_bytes());
}
pub(crate) fn put_f64s(buf: &mut [u8], off: usize, v: &[f64]) {
    for (i, x) in v.iter().enumerate() {
        put_f64(buf, off + 8 * i, *x);
    }
}
pub(crate) fn put_bools(buf: &mut [u8], off: usize, v: &[bool]) {
    for (i, b) in v.iter().enumerate() {
        buf[off + i] = u8::from(*b);
    }
}

pub(crate) fn get_u8(buf: &[u8], off: usize) -> u8 {
    buf[off]
}
pub(crate) fn get_u16(buf: &[u8], off: usize) -> u16 {
    u16::from_le_bytes([buf[off], buf[off + 1]])
}
pub(crate) fn get_u32(buf: &[u8], off: usize) -> u32 {
    let mut b = [0u8; 4];
    b.copy_from_slice(&buf[off..off + 4]);
    u32::from_le_bytes(b)
}
pub(crate) fn get_u64(buf: &[u8], off: usize) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&buf[off..off + 8]);
    u64::from_le_bytes(b)
}
pub(crate) fn get_f64(buf: &[u8], off: usize) -> f64 {
    f64::from_bits(get_u64(buf, off))
}
pub(crate) fn get_f64s<const N: usize>(buf: &[u8], off: usize) -> [f64; N] {
    let mut out = [0.0; N];
    for (i, x) in out.iter_mut().enumerate() {
        *x = get_f64(buf, off + 8 * i);
    }
    out
}
/// Bools on the wire are one byte, 0 or 1; anything else means the peer is not speaking our
/// protocol, so it is an error rather than "truthy".
pub(crate) fn get_bool(buf: &[u8], off: usize, field: &'static str) -> Result<bool, CodecError> {
    match buf[off] {
        0 => Ok(false),
        1 => Ok(true),
        value => Err(CodecError::InvalidBool { field, value }),
    }
}
pub(crate) fn get_bools<const N: usize>(
    buf: &[u8],
    off: usize,
    field: &'static str,
) -> Result<[bool; N], CodecError> {
    let mut out = [false; N];
    for (i, x) in out.iter_mut().enumerate() {
        *x = get_bool(buf, off + i, field)?;
    }
    Ok(out)
}
