//! A seeded byte mutator: the operations of coverage-free fuzzers (bit flips, interesting
//! values, insertions, deletions, duplications, splices of another input), so the same seed
//! replays the same inputs.

use rand::Rng;

/// Values that sit on the edges of lengths and counts.
const INTERESTING: [u64; 10] = [
    0,
    1,
    0x7F,
    0x80,
    0xFF,
    0xFFFF,
    0x7FFF_FFFF,
    0xFFFF_FFFF,
    0x7FFF_FFFF_FFFF_FFFF,
    u64::MAX,
];

/// Writes into `out` a mutation of `input` (1–4 operations; `other` may be spliced in).
pub fn mutate(rng: &mut impl Rng, input: &[u8], other: &[u8], out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(input);
    for _ in 0..rng.gen_range(1..=4) {
        apply(rng, other, out);
    }
}

fn apply(rng: &mut impl Rng, other: &[u8], b: &mut Vec<u8>) {
    let len = b.len();
    let pos = |rng: &mut dyn rand::RngCore| if len == 0 { 0 } else { rng.gen_range(0..len) };
    match rng.gen_range(0..8) {
        0 if len > 0 => {
            let p = pos(rng);
            b[p] ^= 1 << rng.gen_range(0..8);
        }
        1 if len > 0 => {
            let p = pos(rng);
            b[p] = rng.gen();
        }
        2 if len >= 8 => {
            // An interesting 1-, 2-, 4- or 8-byte little-endian value.
            let width = [1, 2, 4, 8][rng.gen_range(0..4)];
            let p = rng.gen_range(0..=len - width);
            let v = INTERESTING[rng.gen_range(0..INTERESTING.len())];
            b[p..p + width].copy_from_slice(&v.to_le_bytes()[..width]);
        }
        3 => {
            let p = if len == 0 { 0 } else { rng.gen_range(0..=len) };
            let n = rng.gen_range(1..=16);
            let bytes: Vec<u8> = (0..n).map(|_| rng.gen()).collect();
            b.splice(p..p, bytes);
        }
        4 if len > 1 => {
            let p = pos(rng);
            let n = rng.gen_range(1..=(len - p).min(64));
            b.drain(p..p + n);
        }
        5 if len > 1 => {
            let p = pos(rng);
            let n = rng.gen_range(1..=(len - p).min(64));
            let copy = b[p..p + n].to_vec();
            let at = rng.gen_range(0..=len);
            b.splice(at..at, copy);
        }
        6 if !other.is_empty() => {
            // Splice: our head, the other input's tail.
            let cut = if len == 0 { 0 } else { rng.gen_range(0..=len) };
            let from = rng.gen_range(0..other.len());
            b.truncate(cut);
            b.extend_from_slice(&other[from..]);
        }
        7 if len > 0 => b.truncate(rng.gen_range(0..len)),
        _ => b.push(rng.gen()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutations_are_seeded_and_change_the_input() {
        let input = b"the quick brown fox jumps over the lazy dog".to_vec();
        let run = |seed| {
            let mut rng = farl_core::rng::rng_from_seed(seed);
            let mut out = Vec::new();
            (0..50)
                .map(|_| {
                    mutate(&mut rng, &input, b"other", &mut out);
                    out.clone()
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3), run(4));
        assert!(run(3).iter().filter(|m| **m != input).count() > 40);
    }
}
