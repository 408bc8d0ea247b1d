//! Discrete regression in symlog space (TD-MPC2): a scalar is squashed by symlog, clamped to
//! [vmin, vmax] and spread over the two nearest of `bins` evenly spaced atoms; a prediction is
//! decoded as the softmax-weighted atom, mapped back with symexp.

use serde::{Deserialize, Serialize};

use crate::nn::activation::fast_exp;

/// sign(x)·ln(1 + |x|).
pub fn symlog(x: f32) -> f32 {
    x.signum() * x.abs().ln_1p()
}

/// Inverse of [`symlog`]: sign(x)·(e^|x| − 1).
pub fn symexp(x: f32) -> f32 {
    x.signum() * x.abs().exp_m1()
}

/// Atom layout of the two-hot encoding.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TwoHot {
    /// Number of atoms.
    pub bins: usize,
    /// Smallest atom (symlog space).
    pub vmin: f32,
    /// Largest atom (symlog space).
    pub vmax: f32,
}

impl TwoHot {
    /// 101 atoms on [−10, 10] in symlog space (TD-MPC2's).
    pub const DEFAULT: TwoHot = TwoHot {
        bins: 101,
        vmin: -10.0,
        vmax: 10.0,
    };

    fn width(&self) -> f32 {
        (self.vmax - self.vmin) / (self.bins - 1) as f32
    }

    /// Writes the two-hot encoding of `x` into `out` (length `bins`).
    pub fn encode_into(&self, x: f32, out: &mut [f32]) {
        assert_eq!(out.len(), self.bins, "two-hot buffer");
        out.fill(0.0);
        let s = symlog(x).clamp(self.vmin, self.vmax);
        let pos = (s - self.vmin) / self.width();
        let lo = (pos.floor() as usize).min(self.bins - 1);
        let frac = pos - lo as f32;
        if lo + 1 < self.bins {
            out[lo] = 1.0 - frac;
            out[lo + 1] = frac;
        } else {
            out[lo] = 1.0;
        }
    }

    /// Two-hot encodings of a batch, row-major `(values.len(), bins)`.
    pub fn encode_batch(&self, values: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; values.len() * self.bins];
        for (v, row) in values.iter().zip(out.chunks_exact_mut(self.bins)) {
            self.encode_into(*v, row);
        }
        out
    }

    /// Decodes a probability vector (sums to 1) back to a scalar.
    pub fn decode_probs(&self, probs: &[f32]) -> f32 {
        let w = self.width();
        let s: f32 = probs
            .iter()
            .enumerate()
            .map(|(i, p)| p * (self.vmin + i as f32 * w))
            .sum();
        symexp(s)
    }

    /// Decodes logits: the softmax's expectation over the atoms, then symexp. One pass with no
    /// allocation, over 8 lanes of partial sums so it vectorises (it runs once per row of every
    /// MPPI step and every Q target).
    pub fn decode_logits(&self, logits: &[f32]) -> f32 {
        const LANES: usize = 8;
        let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let w = self.width();
        let (mut z, mut s) = ([0.0f32; LANES], [0.0f32; LANES]);
        let mut chunks = logits.chunks_exact(LANES);
        for (c, chunk) in chunks.by_ref().enumerate() {
            for j in 0..LANES {
                let e = fast_exp(chunk[j] - m);
                z[j] += e;
                s[j] += e * (self.vmin + (c * LANES + j) as f32 * w);
            }
        }
        let tail = logits.len() - chunks.remainder().len();
        for (j, &l) in chunks.remainder().iter().enumerate() {
            let e = fast_exp(l - m);
            z[j] += e;
            s[j] += e * (self.vmin + (tail + j) as f32 * w);
        }
        symexp(s.iter().sum::<f32>() / z.iter().sum::<f32>())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn logits_decode_to_the_softmax_expectation() {
        let th = TwoHot::DEFAULT;
        let mut rng = farl_core::rng::rng_from_seed(3);
        for scale in [0.1f32, 1.0, 5.0, 30.0] {
            let logits: Vec<f32> = (0..th.bins)
                .map(|_| scale * rand::Rng::gen_range(&mut rng, -1.0f32..1.0))
                .collect();
            let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let e: Vec<f64> = logits.iter().map(|l| ((l - m) as f64).exp()).collect();
            let z: f64 = e.iter().sum();
            let p: Vec<f32> = e.iter().map(|v| (v / z) as f32).collect();
            let (fast, exact) = (th.decode_logits(&logits), th.decode_probs(&p));
            assert!(
                (fast - exact).abs() <= 1e-4 * exact.abs().max(1.0),
                "{fast} vs {exact}"
            );
        }
    }

    #[test]
    fn encode_decode_round_trips() {
        let th = TwoHot::DEFAULT;
        for &x in &[0.0f32, 1e-3, -0.37, 1.0, 2.5, -7.0, 123.4, -5000.0, 20000.0] {
            let mut buf = vec![0.0; th.bins];
            th.encode_into(x, &mut buf);
            assert!((buf.iter().sum::<f32>() - 1.0).abs() < 1e-6);
            assert!(buf.iter().filter(|&&p| p > 0.0).count() <= 2);
            let back = th.decode_probs(&buf);
            assert!((back - x).abs() <= 1e-3 * x.abs().max(1.0), "{x} -> {back}");
        }
        // Beyond the range, values clamp to the outermost atom.
        let mut buf = vec![0.0; th.bins];
        th.encode_into(1e9, &mut buf);
        assert_eq!(buf[th.bins - 1], 1.0);
        assert!((th.decode_probs(&buf) - symexp(10.0)).abs() < 1.0);
        assert!((symexp(symlog(-3.3)) + 3.3).abs() < 1e-5);
    }
}
