//! Model inputs from trajectories: train/validation splits, padded minibatches, and the one
//! function that builds a step's input vector, shared by training batches and online rollouts so
//! the two can never disagree.
//!
//! The input at step t is the observation o_t in the chosen encoding, optionally followed by a
//! one-hot of the previous action a_{t−1} (all zeros at t = 0). Whether past actions are fed in is
//! PAPER.md open question 6; it is a config switch, with the observation alone being the paper's
//! notation p(a_t | o_{1:t}).

use super::{Dataset, Trajectory};
use crate::config::{EnvConfig, ObsEncoding};
use crate::env::grid_pinpad::{ACTIONS, Grid};
use crate::env::obs;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

/// What goes into the model at each step.
#[derive(Clone, Debug)]
pub struct InputSpec {
    pub grid: Grid,
    pub encoding: ObsEncoding,
    /// Append a one-hot of the previous action.
    pub prev_action: bool,
}

impl InputSpec {
    /// The input layout for an environment.
    pub fn new(env: &EnvConfig, encoding: ObsEncoding, prev_action: bool) -> InputSpec {
        InputSpec {
            grid: Grid::new(env),
            encoding,
            prev_action,
        }
    }

    /// Length of the observation part.
    pub fn obs_dim(&self) -> usize {
        obs::obs_dim(self.encoding, &self.grid)
    }

    /// Length of one input vector.
    pub fn dim(&self) -> usize {
        self.obs_dim() + if self.prev_action { ACTIONS } else { 0 }
    }

    /// Writes the input for an agent at `agent` on `cells`, after `prev` (None at t = 0).
    pub fn write(&self, cells: &[u8], agent: u16, prev: Option<usize>, out: &mut [f32]) {
        let (o, a) = out.split_at_mut(self.obs_dim());
        obs::write(self.encoding, &self.grid, cells, agent, o);
        if self.prev_action {
            a.fill(0.0);
            if let Some(p) = prev {
                a[p] = 1.0;
            }
        }
    }
}

/// Splits `n` trajectories into (train, validation) index lists, `val_fraction` held out,
/// shuffled with `seed`.
pub fn split(n: usize, val_fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut idx: Vec<usize> = (0..n).collect();
    idx.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let n_val = ((n as f64) * val_fraction).round() as usize;
    let val = idx.split_off(n - n_val.min(n));
    (idx, val)
}

/// A padded minibatch of whole trajectories, time-major within each sequence ([batch, steps, …]).
#[derive(Clone, Debug, PartialEq)]
pub struct SeqBatch {
    pub batch: usize,
    /// Padded length: the longest trajectory in the batch.
    pub steps: usize,
    pub input_dim: usize,
    /// [batch, steps, input_dim]; zeros where padded.
    pub inputs: Vec<f32>,
    /// [batch, steps] target actions a_t (0 where padded).
    pub actions: Vec<usize>,
    /// [batch, steps]: 1 for real steps, 0 for padding.
    pub mask: Vec<f32>,
    /// [batch, steps] the agent's cell after each action (the part of o_{t+1} that changes).
    pub next_cells: Vec<usize>,
    /// [batch, steps] ground-truth subgoal labels (evaluation only; 0 where padded).
    pub subgoals: Vec<u8>,
    /// [batch, steps] ground-truth switch flags (evaluation only).
    pub switches: Vec<bool>,
}

impl SeqBatch {
    /// The batch of the trajectories `indices` of `data`.
    pub fn new(data: &Dataset, indices: &[usize], spec: &InputSpec) -> SeqBatch {
        let trajs: Vec<&Trajectory> = indices.iter().map(|&i| &data.trajectories[i]).collect();
        let steps = trajs.iter().map(|t| t.len()).max().unwrap_or(0);
        let (b, d) = (trajs.len(), spec.dim());
        let mut out = SeqBatch {
            batch: b,
            steps,
            input_dim: d,
            inputs: vec![0.0; b * steps * d],
            actions: vec![0; b * steps],
            mask: vec![0.0; b * steps],
            next_cells: vec![0; b * steps],
            subgoals: vec![0; b * steps],
            switches: vec![false; b * steps],
        };
        for (i, t) in trajs.iter().enumerate() {
            for s in 0..t.len() {
                let at = i * steps + s;
                let prev = s.checked_sub(1).map(|p| t.actions[p] as usize);
                spec.write(
                    &t.cells,
                    t.positions[s],
                    prev,
                    &mut out.inputs[at * d..(at + 1) * d],
                );
                out.actions[at] = t.actions[s] as usize;
                out.mask[at] = 1.0;
                out.next_cells[at] = t.positions[s + 1] as usize;
                out.subgoals[at] = t.subgoals[s];
                out.switches[at] = t.switches[s];
            }
        }
        out
    }

    /// Number of real (unpadded) steps.
    pub fn real_steps(&self) -> usize {
        self.mask.iter().filter(|&&m| m > 0.0).count()
    }
}

/// Endless seeded minibatches over a fixed index set, reshuffled every epoch.
pub struct Sampler {
    indices: Vec<usize>,
    at: usize,
    rng: ChaCha8Rng,
}

impl Sampler {
    /// Minibatches drawn from `indices` with the stream `seed`.
    pub fn new(indices: Vec<usize>, seed: u64) -> Sampler {
        assert!(!indices.is_empty(), "no trajectories to sample from");
        let mut s = Sampler {
            indices,
            at: 0,
            rng: ChaCha8Rng::seed_from_u64(seed),
        };
        s.indices.shuffle(&mut s.rng);
        s
    }

    /// The next `size` indices (wrapping into a fresh shuffle at the end of an epoch).
    pub fn next_indices(&mut self, size: usize) -> Vec<usize> {
        let mut out = Vec::with_capacity(size);
        while out.len() < size {
            if self.at == self.indices.len() {
                self.indices.shuffle(&mut self.rng);
                self.at = 0;
            }
            let take = (size - out.len()).min(self.indices.len() - self.at);
            out.extend_from_slice(&self.indices[self.at..self.at + take]);
            self.at += take;
        }
        out
    }
}
