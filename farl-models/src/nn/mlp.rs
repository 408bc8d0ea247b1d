//! Runtime-sized dense layers and the multi-layer perceptron builder.

use dfdx::prelude::*;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::activation::Activation;
use super::ops::{bias_act, layer_norm_act, matmul_w, simnorm};
use super::params::{claim_scalars, ParamId, ParamStore, MAX_LAYER_WIDTH};
use super::{Dev, Mat};
use crate::error::{ModelError, Result};

/// LayerNorm's ε.
pub const LN_EPS: f32 = 1e-5;

/// Weight initialisation (seeded).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Init {
    /// Orthogonal weights scaled by `gain`, zero biases (CleanRL/PPO default; gain √2 hidden).
    Orthogonal {
        /// Scale of the orthogonal matrix.
        gain: f32,
    },
    /// Uniform in ±√(6 / fan_in) (He/Kaiming, for ReLU-like activations), zero biases.
    Kaiming,
}

impl Default for Init {
    fn default() -> Self {
        Init::Orthogonal {
            gain: std::f32::consts::SQRT_2,
        }
    }
}

/// One dense layer: `act(LN(x W + b))` when `layer_norm` (TD-MPC2's NormedLinear), else
/// `act(x W + b)`.
#[derive(Clone, Debug, PartialEq)]
pub struct Linear {
    /// `(in, out)` weight.
    pub w: ParamId,
    /// `(1, out)` bias.
    pub b: ParamId,
    /// LayerNorm `(γ, β)`, each `(1, out)`.
    pub ln: Option<(ParamId, ParamId)>,
    /// Activation after the layer.
    pub act: Activation,
    /// Input width.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
}

impl Linear {
    /// Adds a layer's parameters to `store`. `gain` scales the init (0 gives zero weights, used for
    /// heads that should start neutral).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        store: &mut ParamStore,
        name: &str,
        in_dim: usize,
        out_dim: usize,
        layer_norm: bool,
        act: Activation,
        init: Init,
        rng: &mut impl Rng,
    ) -> Self {
        let w_vals = match init {
            Init::Orthogonal { gain } => orthogonal(in_dim, out_dim, gain, rng),
            Init::Kaiming => {
                let bound = (6.0 / in_dim as f32).sqrt();
                (0..in_dim * out_dim)
                    .map(|_| rng.gen_range(-bound..=bound))
                    .collect()
            }
        };
        let w = store.add(format!("{name}.w"), in_dim, out_dim, w_vals);
        let b = store.add(format!("{name}.b"), 1, out_dim, vec![0.0; out_dim]);
        let ln = layer_norm.then(|| {
            let g = store.add(format!("{name}.ln.g"), 1, out_dim, vec![1.0; out_dim]);
            let bt = store.add(format!("{name}.ln.b"), 1, out_dim, vec![0.0; out_dim]);
            (g, bt)
        });
        Self {
            w,
            b,
            ln,
            act,
            in_dim,
            out_dim,
        }
    }

    /// Forward pass; the tape of `x` records it.
    pub fn forward<T: Tape<f32, Dev>>(&self, store: &ParamStore, x: Mat<T>) -> Mat<T> {
        assert_eq!(x.shape().1, self.in_dim, "Linear input width");
        let h = matmul_w(x, store.get(self.w));
        match self.ln {
            Some((g, b)) => layer_norm_act(
                h,
                store.get(self.b),
                store.get(g),
                store.get(b),
                LN_EPS,
                self.act,
            ),
            None => bias_act(h, store.get(self.b), self.act),
        }
    }

    /// Every parameter of the layer.
    pub fn params(&self) -> Vec<ParamId> {
        let mut v = vec![self.w, self.b];
        if let Some((g, b)) = self.ln {
            v.extend([g, b]);
        }
        v
    }
}

/// An orthogonal `(rows, cols)` matrix (row-major) times `gain`: Gram–Schmidt on a Gaussian matrix.
fn orthogonal(rows: usize, cols: usize, gain: f32, rng: &mut impl Rng) -> Vec<f32> {
    if gain == 0.0 {
        return vec![0.0; rows * cols];
    }
    // Orthonormalise the `k` vectors of length `n` where n ≥ k, then lay them out as rows or cols.
    let (n, k) = if rows >= cols {
        (rows, cols)
    } else {
        (cols, rows)
    };
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(k);
    while q.len() < k {
        let mut v: Vec<f64> = (0..n)
            .map(|_| rng.sample::<f64, _>(StandardNormal))
            .collect();
        for _ in 0..2 {
            for u in &q {
                let d: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(u).for_each(|(a, b)| *a -= d * b);
            }
        }
        let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        if norm > 1e-6 {
            v.iter_mut().for_each(|a| *a /= norm);
            q.push(v);
        }
    }
    let mut out = vec![0.0f32; rows * cols];
    for (j, u) in q.iter().enumerate() {
        for (i, &x) in u.iter().enumerate() {
            let (r, c) = if rows >= cols { (i, j) } else { (j, i) };
            out[r * cols + c] = gain * x as f32;
        }
    }
    out
}

/// One layer of an [`MlpBuilder`]: width, LayerNorm, activation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LayerSpec {
    /// Output width.
    pub out: usize,
    /// LayerNorm before the activation.
    pub layer_norm: bool,
    /// Activation.
    pub act: Activation,
}

/// A multi-layer perceptron over a [`ParamStore`].
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    /// Layers in order.
    pub layers: Vec<Linear>,
    /// SimNorm group size applied to the output, if any.
    pub simnorm: Option<usize>,
}

impl Mlp {
    /// Multiply-adds of the weight products per input row (a forward pass; a training step's
    /// two backward products take twice as many).
    pub fn macs_per_row(&self) -> usize {
        self.layers.iter().map(|l| l.in_dim * l.out_dim).sum()
    }

    /// Starts a builder for an MLP reading `in_dim` inputs.
    pub fn builder(in_dim: usize) -> MlpBuilder {
        MlpBuilder {
            in_dim,
            layers: Vec::new(),
            simnorm: None,
            init: Init::default(),
            out_gain: None,
        }
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.layers[0].in_dim
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.layers.last().expect("at least one layer").out_dim
    }

    /// Forward pass; the tape of `x` records it.
    pub fn forward<T: Tape<f32, Dev>>(&self, store: &ParamStore, x: Mat<T>) -> Mat<T> {
        let mut h = x;
        for l in &self.layers {
            h = l.forward(store, h);
        }
        match self.simnorm {
            Some(g) => simnorm(h, g),
            None => h,
        }
    }

    /// Every parameter, in layer order.
    pub fn params(&self) -> Vec<ParamId> {
        self.layers.iter().flat_map(|l| l.params()).collect()
    }
}

/// Builder for [`Mlp`]: `Mlp::builder(39).hidden(256, Relu).hidden(256, Relu).out(8, Tanh)`.
#[derive(Clone, Debug)]
pub struct MlpBuilder {
    in_dim: usize,
    layers: Vec<LayerSpec>,
    simnorm: Option<usize>,
    init: Init,
    out_gain: Option<f32>,
}

impl MlpBuilder {
    /// Adds a hidden layer without LayerNorm.
    pub fn hidden(mut self, width: usize, act: Activation) -> Self {
        self.layers.push(LayerSpec {
            out: width,
            layer_norm: false,
            act,
        });
        self
    }

    /// Adds a hidden layer `Linear → LayerNorm → act` (TD-MPC2 style).
    pub fn hidden_ln(mut self, width: usize, act: Activation) -> Self {
        self.layers.push(LayerSpec {
            out: width,
            layer_norm: true,
            act,
        });
        self
    }

    /// Adds `n` identical hidden layers.
    pub fn hidden_n(mut self, n: usize, width: usize, layer_norm: bool, act: Activation) -> Self {
        for _ in 0..n {
            self.layers.push(LayerSpec {
                out: width,
                layer_norm,
                act,
            });
        }
        self
    }

    /// Adds the output layer (no LayerNorm).
    pub fn out(mut self, width: usize, act: Activation) -> Self {
        self.layers.push(LayerSpec {
            out: width,
            layer_norm: false,
            act,
        });
        self
    }

    /// Adds the output layer with LayerNorm (e.g. before SimNorm).
    pub fn out_ln(self, width: usize, act: Activation) -> Self {
        self.hidden_ln(width, act)
    }

    /// Applies SimNorm with groups of `group` to the output.
    pub fn simnorm(mut self, group: usize) -> Self {
        self.simnorm = Some(group);
        self
    }

    /// Weight initialisation of every layer.
    pub fn init(mut self, init: Init) -> Self {
        self.init = init;
        self
    }

    /// Overrides the init gain of the output layer (0.01 for policy means, 0 for zero-init heads).
    pub fn out_gain(mut self, gain: f32) -> Self {
        self.out_gain = Some(gain);
        self
    }

    /// Creates the parameters in `store` under `name.{i}`, seeded by `rng`. A builder without
    /// layers, a width of 0 or above [`MAX_LAYER_WIDTH`], a SimNorm group that does not divide
    /// the output, or layers past this thread's [`with_scalar_budget`](super::params::with_scalar_budget)
    /// are errors, checked before anything is allocated.
    pub fn build(self, store: &mut ParamStore, name: &str, rng: &mut impl Rng) -> Result<Mlp> {
        let bad = |m: String| Err(ModelError::Config(format!("MLP `{name}`: {m}")));
        if self.layers.is_empty() {
            return bad("needs at least one layer".into());
        }
        let widths = std::iter::once(self.in_dim).chain(self.layers.iter().map(|l| l.out));
        if let Some(w) = widths.clone().find(|w| !(1..=MAX_LAYER_WIDTH).contains(w)) {
            return bad(format!("width {w} is outside 1..={MAX_LAYER_WIDTH}"));
        }
        let out_dim = self.layers.last().map_or(self.in_dim, |l| l.out);
        if let Some(g) = self
            .simnorm
            .filter(|&g| g == 0 || !out_dim.is_multiple_of(g))
        {
            return bad(format!("SimNorm group {g} does not divide {out_dim}"));
        }
        // Widths are bounded, so these products cannot overflow.
        let scalars: usize = widths
            .clone()
            .zip(self.layers.iter())
            .map(|(i, l)| i * l.out + l.out * if l.layer_norm { 3 } else { 1 })
            .sum();
        claim_scalars(name, scalars)?;
        let mut in_dim = self.in_dim;
        let n = self.layers.len();
        let mut layers = Vec::with_capacity(n);
        for (i, spec) in self.layers.iter().enumerate() {
            let init = match (i + 1 == n, self.out_gain, self.init) {
                (true, Some(gain), _) => Init::Orthogonal { gain },
                _ => self.init,
            };
            layers.push(Linear::new(
                store,
                &format!("{name}.{i}"),
                in_dim,
                spec.out,
                spec.layer_norm,
                spec.act,
                init,
                rng,
            ));
            in_dim = spec.out;
        }
        Ok(Mlp {
            layers,
            simnorm: self.simnorm,
        })
    }
}
