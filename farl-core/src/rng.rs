//! Seeding conventions. Every stochastic component takes an explicit `u64` seed and derives the
//! seeds of its parts from it, so the same seed gives the same result on one machine.

use rand::SeedableRng;

/// The RNG farl components use: fast, small, reproducible across platforms.
pub type FarlRng = rand_chacha::ChaCha8Rng;

/// Builds the standard RNG from a seed.
pub fn rng_from_seed(seed: u64) -> FarlRng {
    FarlRng::seed_from_u64(seed)
}

/// Derives an independent child seed (e.g. env `i` of a `VecEnv`, episode `k`), via SplitMix64
/// so nearby inputs give unrelated outputs.
pub fn derive_seed(seed: u64, stream: u64) -> u64 {
    let mut z = seed
        ^ stream
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(0x6A09_E667_F3BC_C909);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn same_seed_same_stream_and_children_differ() {
        let a: Vec<u32> = (0..4)
            .map(|_| 0)
            .scan(rng_from_seed(7), |r, _: u32| Some(r.gen()))
            .collect();
        let b: Vec<u32> = (0..4)
            .map(|_| 0)
            .scan(rng_from_seed(7), |r, _: u32| Some(r.gen()))
            .collect();
        assert_eq!(a, b);
        assert_ne!(derive_seed(7, 0), derive_seed(7, 1));
        assert_ne!(derive_seed(7, 0), derive_seed(8, 0));
    }
}
