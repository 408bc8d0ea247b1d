//! Named parameter storage. Every trainable network keeps its tensors in one [`ParamStore`], so the
//! optimiser, Polyak averaging and checkpoints treat any network as a flat, ordered list.

use dfdx::prelude::*;

use super::{Dev, Grads, Mat, Tp};
use crate::error::{ModelError, Result};

/// Index of a parameter in its [`ParamStore`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ParamId(pub usize);

/// The next value of the process-wide version counter (see [`ParamStore::version`]).
fn next_version() -> u64 {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

/// The widest layer input or output an MLP may have (any observation fits).
pub const MAX_LAYER_WIDTH: usize = farl_core::validate::MAX_DIM;

thread_local! {
    /// Parameter values this thread may still create (`None`: no limit); see [`with_scalar_budget`].
    static SCALAR_BUDGET: std::cell::Cell<Option<usize>> = const { std::cell::Cell::new(None) };
}

/// Runs `build` allowing the MLP layers it creates on this thread at most `scalars` parameter
/// values in all: a layer past the budget is an error before its memory is allocated. Checkpoint
/// loading builds a network from its stored config this way, so a crafted config that describes
/// a network larger than the file's values is refused rather than aborting the process.
pub fn with_scalar_budget<R>(scalars: usize, build: impl FnOnce() -> R) -> R {
    struct Restore(Option<usize>);
    impl Drop for Restore {
        fn drop(&mut self) {
            SCALAR_BUDGET.set(self.0);
        }
    }
    let _restore = Restore(SCALAR_BUDGET.replace(Some(scalars)));
    build()
}

/// Takes `n` values from this thread's budget, or says the network is larger than allowed.
pub(crate) fn claim_scalars(what: &str, n: usize) -> Result<()> {
    match SCALAR_BUDGET.get() {
        None => Ok(()),
        Some(left) if n <= left => {
            SCALAR_BUDGET.set(Some(left - n));
            Ok(())
        }
        Some(left) => Err(ModelError::Config(format!(
            "`{what}` needs {n} parameter values, only {left} are allowed (the network is larger than its checkpoint)"
        ))),
    }
}

/// Ordered, named `(rows, cols)` parameter tensors of one network.
#[derive(Clone, Debug)]
pub struct ParamStore {
    dev: Dev,
    names: Vec<String>,
    tensors: Vec<Mat>,
    version: u64,
}

impl Default for ParamStore {
    fn default() -> Self {
        Self::new()
    }
}

impl ParamStore {
    /// An empty store on the CPU.
    pub fn new() -> Self {
        Self {
            dev: Dev::default(),
            names: Vec::new(),
            tensors: Vec::new(),
            version: next_version(),
        }
    }

    /// The device tensors are created on.
    pub fn dev(&self) -> &Dev {
        &self.dev
    }

    /// Adds a parameter with row-major initial values. Names must be unique.
    pub fn add(
        &mut self,
        name: impl Into<String>,
        rows: usize,
        cols: usize,
        values: Vec<f32>,
    ) -> ParamId {
        let name = name.into();
        assert!(
            !self.names.contains(&name),
            "duplicate parameter name `{name}`"
        );
        assert_eq!(values.len(), rows * cols, "parameter `{name}` values");
        self.names.push(name);
        self.tensors
            .push(self.dev.tensor_from_vec(values, (rows, cols)));
        self.version = next_version();
        ParamId(self.tensors.len() - 1)
    }

    /// Number of parameter tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// True when the store holds no parameters.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Total number of scalars.
    pub fn num_scalars(&self) -> usize {
        self.tensors.iter().map(|t| t.shape().0 * t.shape().1).sum()
    }

    /// The tensor of a parameter (no tape: gradients reach it through a taped input).
    pub fn get(&self, id: ParamId) -> &Mat {
        &self.tensors[id.0]
    }

    /// The parameter with its own tape, for uses where no taped input flows into the op
    /// (e.g. a state-independent log-std); the tape merges into the loss's.
    pub fn traced(&self, id: ParamId) -> Mat<Tp> {
        self.tensors[id.0].clone().leaky_traced()
    }

    /// Name of a parameter.
    pub fn name(&self, id: ParamId) -> &str {
        &self.names[id.0]
    }

    /// `(rows, cols)` of a parameter.
    pub fn shape(&self, id: ParamId) -> (usize, usize) {
        *self.tensors[id.0].shape()
    }

    /// All ids in insertion order.
    pub fn ids(&self) -> impl Iterator<Item = ParamId> {
        (0..self.tensors.len()).map(ParamId)
    }

    /// Row-major values of a parameter.
    pub fn values(&self, id: ParamId) -> Vec<f32> {
        self.tensors[id.0].as_vec()
    }

    /// Overwrites a parameter's values (same length).
    pub fn set_values(&mut self, id: ParamId, values: &[f32]) -> Result<()> {
        let (r, c) = self.shape(id);
        if values.len() != r * c {
            return Err(ModelError::Dim {
                what: format!("parameter `{}`", self.names[id.0]),
                expected: r * c,
                got: values.len(),
            });
        }
        self.tensors[id.0].copy_from(values);
        self.version = next_version();
        Ok(())
    }

    /// Gradient of a parameter in `grads` (zeros if no gradient reached it). Takes `&mut` because
    /// dfdx allocates the zero gradient on first access.
    pub fn grad<'g>(&self, grads: &'g mut Grads, id: ParamId) -> &'g [f32] {
        grads
            .get_or_alloc_mut(&self.tensors[id.0])
            .expect("CPU gradient allocation")
            .as_slice()
    }

    /// Adds every parameter's gradient in `from` to its gradient in `into` (the gradients of
    /// two parts of one batch, computed apart, make the batch's).
    pub fn add_grads(&self, into: &mut Grads, from: &mut Grads) {
        for t in &self.tensors {
            let g = from.get_or_alloc_mut(t).expect("CPU gradient allocation");
            let acc = into.get_or_alloc_mut(t).expect("CPU gradient allocation");
            acc.iter_mut().zip(g.iter()).for_each(|(a, b)| *a += b);
        }
    }

    /// Counter bumped on every change, so cached inference copies know when to refresh.
    ///
    /// Versions are drawn from one process-wide counter, so two stores share one only when one
    /// is an unchanged clone of the other: a version identifies parameter values, not just a
    /// store's edits (what lets a critic keep a copy of a policy until the policy changes).
    pub fn version(&self) -> u64 {
        self.version
    }

    pub(crate) fn bump(&mut self) {
        self.version = next_version();
    }

    pub(crate) fn tensor_mut(&mut self, id: ParamId) -> &mut Mat {
        &mut self.tensors[id.0]
    }

    /// Names and shapes, for checkpoint headers and shape checks.
    pub fn layout(&self) -> Vec<(String, usize, usize)> {
        self.ids()
            .map(|id| {
                let (r, c) = self.shape(id);
                (self.names[id.0].clone(), r, c)
            })
            .collect()
    }

    /// All values concatenated in id order.
    pub fn flat(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.num_scalars());
        for t in &self.tensors {
            out.extend(t.as_vec());
        }
        out
    }

    /// Copies every value from another store with the same layout.
    pub fn copy_from_store(&mut self, other: &ParamStore) -> Result<()> {
        self.check_same_layout(other, "copy_from_store")?;
        for id in other.ids() {
            let v = other.values(id);
            self.tensors[id.0].copy_from(&v);
        }
        self.version = next_version();
        Ok(())
    }

    /// Polyak update of every parameter from a store with the same layout:
    /// `self ← (1 − τ)·self + τ·online` (target networks).
    pub fn polyak_from(&mut self, online: &ParamStore, tau: f32) -> Result<()> {
        self.check_same_layout(online, "polyak_from")?;
        let ids: Vec<ParamId> = self.ids().collect();
        super::optim::polyak_update(self, &ids, online, &ids, tau);
        Ok(())
    }

    pub(crate) fn check_same_layout(&self, other: &ParamStore, what: &str) -> Result<()> {
        if self.layout() != other.layout() {
            return Err(ModelError::Config(format!(
                "{what}: parameter layouts differ ({} vs {} tensors)",
                self.len(),
                other.len()
            )));
        }
        Ok(())
    }
}
