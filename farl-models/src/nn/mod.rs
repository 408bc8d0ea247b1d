//! farl's layer set on dfdx's runtime-shaped tensors.
//!
//! dfdx 0.13's ready-made `nn` modules need compile-time sizes, but farl's observation and action
//! sizes are runtime values, so the layers here work on [`Mat`] = `Tensor<(usize, usize), f32, Cpu, T>`.
//! Parameters live in a [`ParamStore`]; the gradient tape rides on the *input* (`x.traced(grads)`),
//! parameter gradients are read from the returned `Gradients` by id, and [`Adam`] updates the store.
//!
//! The element-wise parts of a layer (bias + activation, LayerNorm + activation, SimNorm) are fused
//! tape ops ([`ops`]) with hand-written backward passes, and so is the weight product
//! ([`ops::matmul_w`], farl's packed GEMM in [`gemm`]).
//! [`fast`] holds an allocation-free inference copy of an [`Mlp`] for hot paths (the shield).

pub mod activation;
pub mod fast;
pub mod gemm;
pub mod mlp;
pub mod ops;
pub mod optim;
pub mod params;

pub use activation::Activation;
pub use fast::{FastMlp, FastScratch};
pub use mlp::{Init, LayerSpec, Mlp, MlpBuilder};
pub use optim::{polyak_update, Adam, AdamConfig, StepStats};
pub use params::{ParamId, ParamStore};

use dfdx::prelude::*;
use ndarray::ArrayView2;

/// The device farl-models uses (dfdx's CPU backend).
pub type Dev = Cpu;

/// A runtime-shaped matrix (rows = batch) carrying tape `T` ([`NoneTape`] for data and parameters,
/// [`OwnedTape`] while recording a loss).
pub type Mat<T = NoneTape> = Tensor<(usize, usize), f32, Cpu, T>;

/// A recording tape on the CPU.
pub type Tp = OwnedTape<f32, Cpu>;

/// Gradients returned by `loss.backward()`.
pub type Grads = Gradients<f32, Cpu>;

/// Builds a matrix from row-major values.
pub fn mat(dev: &Dev, rows: usize, cols: usize, values: Vec<f32>) -> Mat {
    assert_eq!(
        values.len(),
        rows * cols,
        "mat: {rows}x{cols} needs {} values",
        rows * cols
    );
    dev.tensor_from_vec(values, (rows, cols))
}

/// Builds a matrix from an `ndarray` view (copied; any layout).
pub fn mat_from_view(dev: &Dev, v: ArrayView2<'_, f32>) -> Mat {
    let (r, c) = v.dim();
    let values: Vec<f32> = match v.as_slice() {
        Some(s) => s.to_vec(),
        None => v.iter().copied().collect(),
    };
    mat(dev, r, c, values)
}

/// Reads a matrix (any tape) into a row-major `Vec`.
pub fn to_vec<T>(m: &Mat<T>) -> Vec<f32> {
    m.as_vec()
}

/// Starts recording: the input gets a fresh tape, so every op downstream is differentiated.
pub fn trace(x: Mat) -> Mat<Tp> {
    x.leaky_traced()
}
