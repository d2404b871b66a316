//! tempo: an experiment-sweep and ablation framework reproducing "Emergent temporal abstractions
//! in autoregressive models enable hierarchical reinforcement learning" (arXiv:2512.20605).
//!
//! Data flow (DESIGN.md): a [`config::Config`] drives the stages
//! data → base → {probe, control} → meta | compile → rl. The modules follow that order:
//! [`env`] and [`expert`] make demonstrations, [`data`] stores them as MCAP, [`tensor`] is the
//! differentiable core every model is built on, [`eval`] scores policies in the environment.

pub mod bench;
pub mod cli;
pub mod config;
pub mod data;
pub mod env;
pub mod eval;
pub mod fsio;
pub mod meta;
pub mod model;
pub mod nn;
pub mod probe;
pub mod progress;
pub mod seed;
pub mod sweep;
pub mod tensor;
