//! tempo: an experiment-sweep and ablation framework reproducing "Emergent temporal abstractions
//! in autoregressive models enable hierarchical reinforcement learning" (arXiv:2512.20605).
//!
//! Data flow (docs/architecture.md): a [`Config`] drives the stages data → base →
//! {probe, control} → meta of [`stages`]; [`sweep`] expands sweep files into their jobs and runs
//! them. Below the stages: [`env`] (the environment interface and gridworld-pinpad), [`data`]
//! (datasets as MCAP, batches), [`eval`] (rollouts and metrics), [`train`] (the one training
//! loop), [`nn`] (layers) on [`tensor`] (the differentiable core), and [`config`] (presets,
//! sections, overrides). [`cli`] is the command line.

pub mod analysis;
pub mod bench;
pub mod cli;
pub mod config;
pub mod data;
pub mod env;
pub mod eval;
pub mod fsio;
pub mod job;
pub mod nn;
pub mod progress;
pub mod seed;
pub mod stages;
pub mod sweep;
pub mod tensor;
pub mod train;

pub use stages::Config;
