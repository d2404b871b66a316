//! The differentiable core: tensors as pooled `f32` buffers with a [`Shape`], a define-by-run
//! reverse-mode [`Tape`] over coarse fused ops with hand-written backward passes, the named
//! [`ParamStore`], [`AdamW`], safetensors I/O, and a tape-free incremental inference path.
//!
//! Data flow of a training step: parameters (store) → `Tape::new(&store)` → ops build the graph
//! and compute values → `tape.backward(loss)` → [`Grads`] (frozen parameters have none) →
//! [`clip_grad_norm`] → [`AdamW::step`] updates the store. Rollouts use [`infer`] instead: the same
//! forward kernels stepping one time step for B sequences with cached keys/values or states.
//!
//! ```
//! use rand::SeedableRng;
//! use tempo::tensor::{AdamW, Init, ParamStore, Tape, clip_grad_norm};
//!
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
//! let mut store = ParamStore::new();
//! let w = store.add("fc.weight", [4, 3], Init::fan_in(0.1), &mut rng).unwrap();
//! let b = store.add("fc.bias", [4], Init::Constant(0.0), &mut rng).unwrap();
//! let mut opt = AdamW::new(1e-3, 0.03);
//! let mut tape = Tape::new(&store);
//! let x = tape.input(&[0.5; 6], [2, 3]);
//! let (wv, bv) = (tape.param(w), tape.param(b));
//! let logits = tape.linear(x, wv, Some(bv));
//! let loss = tape.cross_entropy(logits, &[1, 3], None);
//! let mut grads = tape.backward(loss).unwrap();
//! drop(tape); // releases the borrow of the store; buffers return to the pool
//! clip_grad_norm(&mut grads, 1.0);
//! opt.step(&mut store, &grads);
//! ```

pub mod gemm;
pub mod gradcheck;
pub mod infer;
pub mod io;
pub mod ops;
pub mod optim;
pub mod params;
pub mod pool;
pub mod shape;
pub mod tape;
pub mod vecmath;

pub use ops::attention::{RelBias, t5_bucket, t5_buckets};
pub use ops::recurrent::{GruRefs, GruWeights};
pub use optim::{AdamW, clip_grad_norm};
pub use params::{FanMode, Grads, Init, Param, ParamError, ParamId, ParamStore};
pub use pool::Buf;
pub use shape::Shape;
pub use tape::{Tape, TapeError, Unary, Var};
