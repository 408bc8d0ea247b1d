//! Allocation-free batched inference copies of [`Mlp`]s, for the shield and rollouts
//! (copying weights into a plain forward pass is the lean path). Matrix products use
//! [`super::gemm::matmul_packed`] (weights packed once, here); bias, LayerNorm and activation are
//! fused in one pass per layer.
//! The numbers match the tape forward pass (same kernels for activations).

use super::activation::{apply_body, Activation};
use super::gemm::{matmul_packed, PackedMatrix};
use super::mlp::{Mlp, LN_EPS};
use super::ops::simnorm_in_place;
use super::params::ParamStore;

#[derive(Clone, Debug)]
struct FastLayer {
    w: PackedMatrix,
    b: Vec<f32>,
    ln: Option<(Vec<f32>, Vec<f32>)>,
    act: Activation,
    in_dim: usize,
    out_dim: usize,
}

/// A frozen copy of an [`Mlp`]'s weights with a plain forward pass.
#[derive(Clone, Debug)]
pub struct FastMlp {
    layers: Vec<FastLayer>,
    simnorm: Option<usize>,
}

/// Reusable buffers for [`FastMlp::forward`]; grows to the largest batch seen, then never
/// allocates again.
#[derive(Clone, Debug, Default)]
pub struct FastScratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

impl FastMlp {
    /// Copies the current weights of `mlp` out of `store`.
    pub fn new(mlp: &Mlp, store: &ParamStore) -> Self {
        let layers = mlp
            .layers
            .iter()
            .map(|l| FastLayer {
                w: PackedMatrix::pack(&store.values(l.w), l.in_dim, l.out_dim),
                b: store.values(l.b),
                ln: l.ln.map(|(g, b)| (store.values(g), store.values(b))),
                act: l.act,
                in_dim: l.in_dim,
                out_dim: l.out_dim,
            })
            .collect();
        Self {
            layers,
            simnorm: mlp.simnorm,
        }
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.layers[0].in_dim
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.layers.last().expect("layers").out_dim
    }

    /// Widest layer (scratch size per row).
    fn max_width(&self) -> usize {
        self.layers.iter().map(|l| l.out_dim).max().unwrap_or(0)
    }

    /// Forward pass of `rows` rows of `x` (row-major, `rows × in_dim`); returns the
    /// `rows × out_dim` output, which lives in `scratch` until its next use.
    pub fn forward<'s>(&self, x: &[f32], rows: usize, scratch: &'s mut FastScratch) -> &'s [f32] {
        assert_eq!(x.len(), rows * self.in_dim(), "FastMlp input length");
        let need = rows * self.max_width();
        if scratch.a.len() < need {
            scratch.a.resize(need, 0.0);
            scratch.b.resize(need, 0.0);
        }
        let mut in_a = false; // whether the current input is in scratch.a
        for (i, l) in self.layers.iter().enumerate() {
            let (src, dst): (&[f32], &mut [f32]) = if i == 0 {
                (x, &mut scratch.a[..rows * l.out_dim])
            } else if in_a {
                (
                    &scratch.a[..rows * l.in_dim],
                    &mut scratch.b[..rows * l.out_dim],
                )
            } else {
                (
                    &scratch.b[..rows * l.in_dim],
                    &mut scratch.a[..rows * l.out_dim],
                )
            };
            l.run(src, rows, dst);
            in_a = i == 0 || !in_a;
        }
        let out_len = rows * self.out_dim();
        let out = if in_a {
            &mut scratch.a[..out_len]
        } else {
            &mut scratch.b[..out_len]
        };
        if let Some(g) = self.simnorm {
            simnorm_in_place(out, g);
        }
        out
    }
}

impl FastLayer {
    fn run(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        let n = self.out_dim;
        matmul_packed(x, rows, &self.w, y);
        epilogue(
            y,
            n,
            &self.b,
            self.ln.as_ref().map(|(g, b)| (&g[..], &b[..])),
            self.act,
        );
    }
}

/// Σ of a slice with 8 independent partial sums, so the loop vectorises (a single running sum
/// cannot be reordered under strict IEEE semantics).
#[inline(always)]
fn sum8(v: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let chunks = v.chunks_exact(8);
    let rest: f32 = chunks.remainder().iter().sum();
    for c in chunks {
        for i in 0..8 {
            acc[i] += c[i];
        }
    }
    acc.iter().sum::<f32>() + rest
}

/// Bias, LayerNorm and activation of one row at a time, while the row is in L1 (a whole
/// 64 × 256 layer output is larger than L1, so separate passes would go through L2 three times).
#[inline(always)]
fn epilogue_body(
    y: &mut [f32],
    n: usize,
    b: &[f32],
    ln: Option<(&[f32], &[f32])>,
    act: Activation,
) {
    for row in y.chunks_exact_mut(n) {
        row.iter_mut().zip(b).for_each(|(u, bb)| *u += bb);
        if let Some((g, bt)) = ln {
            let mean = sum8(row) / n as f32;
            let mut sq = [0.0f32; 8];
            let chunks = row.chunks_exact(8);
            let mut rest = 0.0;
            for u in chunks.remainder() {
                rest += (u - mean) * (u - mean);
            }
            for c in chunks {
                for i in 0..8 {
                    sq[i] += (c[i] - mean) * (c[i] - mean);
                }
            }
            let var = (sq.iter().sum::<f32>() + rest) / n as f32;
            let is = 1.0 / (var + LN_EPS).sqrt();
            for ((u, gg), bb) in row.iter_mut().zip(g).zip(bt) {
                *u = (*u - mean) * is * gg + bb;
            }
        }
        apply_body(act, row, None);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn epilogue_avx512(
    y: &mut [f32],
    n: usize,
    b: &[f32],
    ln: Option<(&[f32], &[f32])>,
    act: Activation,
) {
    epilogue_body(y, n, b, ln, act)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn epilogue_avx2(
    y: &mut [f32],
    n: usize,
    b: &[f32],
    ln: Option<(&[f32], &[f32])>,
    act: Activation,
) {
    epilogue_body(y, n, b, ln, act)
}

/// Adds the bias to every row, then LayerNorm (if any) and the activation, vectorised as wide
/// as the CPU allows.
fn epilogue(y: &mut [f32], n: usize, b: &[f32], ln: Option<(&[f32], &[f32])>, act: Activation) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") && super::activation::has_avx2() {
            // SAFETY: features detected at run time.
            unsafe { epilogue_avx512(y, n, b, ln, act) };
            return;
        }
        if super::activation::has_avx2() {
            // SAFETY: features detected at run time.
            unsafe { epilogue_avx2(y, n, b, ln, act) };
            return;
        }
    }
    epilogue_body(y, n, b, ln, act)
}
