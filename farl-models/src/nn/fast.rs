//! Allocation-free batched inference copies of [`Mlp`]s, for the shield and rollouts (DESIGN §9:
//! copying weights into a plain forward pass is the lean path). Matrix products use
//! `matrixmultiply::sgemm`; bias, LayerNorm and activation are fused in one pass per layer.
//! The numbers match the tape forward pass (same kernels for activations).

use super::activation::Activation;
use super::mlp::{Mlp, LN_EPS};
use super::ops::simnorm_in_place;
use super::params::ParamStore;

#[derive(Clone, Debug)]
struct FastLayer {
    w: Vec<f32>,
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
                w: store.values(l.w),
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
        let (k, n) = (self.in_dim, self.out_dim);
        // SAFETY: slices have the sizes the strides describe (rows×k, k×n, rows×n, row-major).
        unsafe {
            matrixmultiply::sgemm(
                rows,
                k,
                n,
                1.0,
                x.as_ptr(),
                k as isize,
                1,
                self.w.as_ptr(),
                n as isize,
                1,
                0.0,
                y.as_mut_ptr(),
                n as isize,
                1,
            );
        }
        for row in y.chunks_exact_mut(n) {
            row.iter_mut().zip(&self.b).for_each(|(u, bb)| *u += bb);
        }
        if let Some((g, b)) = &self.ln {
            for row in y.chunks_exact_mut(n) {
                let mean = row.iter().sum::<f32>() / n as f32;
                let var = row.iter().map(|u| (u - mean) * (u - mean)).sum::<f32>() / n as f32;
                let is = 1.0 / (var + LN_EPS).sqrt();
                for ((u, gg), bb) in row.iter_mut().zip(g).zip(b) {
                    *u = (*u - mean) * is * gg + bb;
                }
            }
        }
        self.act.apply(y, None);
    }
}
