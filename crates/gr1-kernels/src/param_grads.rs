//! Parameter gradients that gr1's fused training nodes hand over directly, beside candle's
//! gradient store.
//!
//! A candle custom op has at most three inputs, so a whole transformer block in training
//! ([`crate::block`]) goes over its parameters packed into one vector, and
//! candle's backward pass then takes that vector's gradient apart again: a zero-filled tensor
//! and an addition for the pack, for each of its pieces and for each parameter, three passes
//! over every parameter value, plus the pack's copy forward. Inside [`collect`], a block whose
//! parameters are all variables (or frozen) and whose input tracks a gradient (so that the
//! node stays in the graph without them) leaves the parameters out and puts their gradients
//! here instead, keyed by the variable, with the very values the packed path gives.
//! Use it where the parameters' gradients are read, around the forward and backward passes:
//!
//! ```
//! use candle_core::{DType, Device, Tensor, Var};
//! use gr1_kernels::{param_grads, Block, BlockActivation, Kernels, LinearRef, Norm, ScoreMask};
//!
//! # fn main() -> candle_core::Result<()> {
//! let dev = Device::Cpu;
//! let (dim, hidden) = (16, 32);
//! let var = |shape: &[usize]| Var::randn(0f32, 0.2, shape, &dev);
//! let (ln_w, ln_b) = (Var::ones(dim, DType::F32, &dev)?, Var::zeros(dim, DType::F32, &dev)?);
//! let (qkv, proj) = (var(&[3 * dim, dim])?, var(&[dim, dim])?);
//! let (fc1, fc2) = (var(&[hidden, dim])?, var(&[dim, hidden])?);
//! let norm = Norm { weight: ln_w.as_tensor(), bias: ln_b.as_tensor(), eps: 1e-5 };
//! fn linear(w: &Var) -> LinearRef<'_> {
//!     LinearRef { weight: w.as_tensor(), bias: None }
//! }
//! let block = Block {
//!     ln_1: norm, ln_2: norm,
//!     qkv: linear(&qkv), proj: linear(&proj), fc1: linear(&fc1), fc2: linear(&fc2),
//!     transposed: true, activation: Some(BlockActivation::Gelu),
//!     heads: 2, scale: 0.25, mask: ScoreMask::default(),
//!     attn_dropout: 0.0, resid_dropout: (0.0, 0.0),
//! };
//! let x = Var::randn(0f32, 1., (2, 5, dim), &dev)?;
//! let (store, sunk) = param_grads::collect(|| {
//!     let y = gr1_kernels::block(Kernels::FAST, &block, x.as_tensor(), None).expect("training")?;
//!     y.sqr()?.sum_all()?.backward()
//! })?;
//! assert!(store.get(x.as_tensor()).is_some()); // the input's gradient stays in the store
//! assert_eq!(sunk.len(), 6); // one LayerNorm's weight and bias (shared) and four weights
//! for var in [&ln_w, &ln_b, &qkv, &proj, &fc1, &fc2] {
//!     assert!(store.get(var.as_tensor()).is_none());
//!     assert!(param_grads::gradient(var.as_tensor(), &store, &sunk)?.is_some());
//! }
//! # Ok(())
//! # }
//! ```

use std::cell::RefCell;
use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, TensorId};

thread_local! {
    // A thread-local because candle's backward pass has no channel for it: the nodes built
    // inside `collect` reach the gradients' destination only through this.
    static SINK: RefCell<Option<ParamGrads>> = const { RefCell::new(None) };
}

/// The gradients the fused nodes handed over during one [`collect`], by variable.
#[derive(Default)]
pub struct ParamGrads {
    grads: HashMap<TensorId, Tensor>,
}

impl ParamGrads {
    /// The gradient handed over for `var`, if any.
    pub fn get(&self, var: &Tensor) -> Option<&Tensor> {
        self.grads.get(&var.id())
    }

    /// How many variables have a gradient here.
    pub fn len(&self) -> usize {
        self.grads.len()
    }

    /// Whether no gradient was handed over.
    pub fn is_empty(&self) -> bool {
        self.grads.is_empty()
    }
}

/// `var`'s whole gradient: the store's, the handed-over one, or their sum where both exist
/// (a variable used inside a fused block and elsewhere).
pub fn gradient(var: &Tensor, store: &GradStore, sunk: &ParamGrads) -> Result<Option<Tensor>> {
    Ok(match (store.get(var), sunk.get(var)) {
        (Some(a), Some(b)) => Some((a + b)?),
        (a, b) => a.or(b).cloned(),
    })
}

/// Runs `f` (a forward pass and its `backward()`) with the fused nodes built on this thread
/// handing their parameters' gradients over, and returns them with `f`'s result. A node built
/// inside `collect` must also be differentiated inside it (the backward pass says so
/// otherwise); nodes built elsewhere, or on other threads, keep the packed path.
pub fn collect<T, E>(
    f: impl FnOnce() -> std::result::Result<T, E>,
) -> std::result::Result<(T, ParamGrads), E> {
    struct Restore(Option<ParamGrads>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let outer = self.0.take();
            SINK.with(|s| *s.borrow_mut() = outer);
        }
    }
    let outer = SINK.with(|s| s.borrow_mut().replace(ParamGrads::default()));
    let restore = Restore(outer);
    let out = f();
    let sunk = SINK.with(|s| s.borrow_mut().take()).unwrap_or_default();
    drop(restore);
    out.map(|t| (t, sunk))
}

/// Whether nodes built now hand their parameters' gradients over.
pub(crate) fn active() -> bool {
    SINK.with(|s| s.borrow().is_some())
}

/// Hands `grad` over for `var` (added to a gradient already there).
pub(crate) fn deposit(var: &Tensor, grad: Tensor) -> Result<()> {
    SINK.with(|s| {
        let mut s = s.borrow_mut();
        let Some(sink) = s.as_mut() else {
            candle_core::bail!(
                "a fused block built inside gr1_kernels::param_grads::collect was \
                 differentiated outside it: its parameters' gradients have nowhere to go"
            )
        };
        let g = match sink.grads.remove(&var.id()) {
            Some(prev) => (prev + grad)?,
            None => grad,
        };
        sink.grads.insert(var.id(), g);
        Ok(())
    })
}
