//! The differentiable core: tensors as pooled `f32` buffers with a [`Shape`], a define-by-run
//! reverse-mode [`Tape`] over coarse fused ops with hand-written backward passes, the named
//! [`ParamStore`], [`AdamW`], safetensors I/O, and a tape-free incremental inference path.
//!
//! Data flow of a training step: parameters (store) → `Tape::new(&store)` → ops build the graph
//! and compute values → `tape.backward(loss)` → [`Grads`] (frozen parameters have none) →
//! [`clip_grad_norm`] → [`AdamW::step`] updates the store. Rollouts use [`infer`] instead: the same
//! forward kernels stepping one time step for B sequences with cached keys/values or states.

pub mod gemm;
pub mod gradcheck;
pub mod infer;
pub mod io;
pub mod ops;
pub mod optim;
pub mod params;
pub mod pool;
pub mod reference;
pub mod shape;
pub mod tape;

pub use ops::attention::{RelBias, t5_bucket, t5_buckets};
pub use ops::recurrent::{GruRefs, GruWeights};
pub use optim::{AdamW, clip_grad_norm};
pub use params::{FanMode, Grads, Init, Param, ParamError, ParamId, ParamStore};
pub use pool::Buf;
pub use shape::Shape;
pub use tape::{Tape, TapeError, Unary, Var};
