//! Building blocks on the differentiable core ([`crate::tensor`]): parameter groups that register
//! their weights in a [`ParamStore`](crate::tensor::ParamStore) under PyTorch-style names and apply
//! themselves on a [`Tape`](crate::tensor::Tape) (training) or to plain buffers (the tape-free
//! rollout path). Models of the pipeline's stages (the base model, the metacontroller, probes and
//! controllers) are assembled from these in their stage modules under [`crate::stages`].

mod gru;
mod linear;
mod lowrank;
mod transformer;

pub use gru::Gru;
pub use linear::{LayerNorm, Linear, Mlp};
pub use lowrank::LowRank;
pub use transformer::{LN_EPS, StepState, Transformer, TransformerConfig};
