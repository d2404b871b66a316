//! Model inputs from trajectories: train/validation splits, padded minibatches, and the one input
//! layout ([`InputSpec`]) that recorded trajectories and running environments are both written
//! through (the environment's own observation writer, then the previous action), so training
//! batches and online rollouts can never disagree.
//!
//! The input at step t is the observation o_t in the chosen encoding, optionally followed by the
//! previous action a_{t−1} (a one-hot for discrete actions; all zeros at t = 0). Whether past
//! actions are fed in is an open question (docs/paper.md, Q6); it is a config switch, the
//! observation alone being the paper's notation p(a_t | o_{1:t}).

use super::Dataset;
use crate::env::{ActionSpace, Actions, Environment, ObsEncoding, Rules, Trajectory};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

/// What goes into the model at each step.
#[derive(Clone, Debug)]
pub struct InputSpec {
    /// The environment.
    pub rules: Arc<dyn Rules>,
    /// How observations are laid out.
    pub encoding: ObsEncoding,
    /// Append the previous action (a one-hot, or the action vector).
    pub prev_action: bool,
}

impl InputSpec {
    /// The input layout for an environment.
    pub fn new(rules: Arc<dyn Rules>, encoding: ObsEncoding, prev_action: bool) -> InputSpec {
        InputSpec {
            rules,
            encoding,
            prev_action,
        }
    }

    /// Length of the observation part.
    pub fn obs_dim(&self) -> usize {
        self.rules.obs_dim(self.encoding)
    }

    /// Length of one input vector.
    pub fn dim(&self) -> usize {
        let prev = if self.prev_action {
            self.rules.action_space().input_dim()
        } else {
            0
        };
        self.obs_dim() + prev
    }

    /// Writes the input at step `s` of a recorded trajectory (after action s − 1).
    pub fn write_recorded(&self, t: &Trajectory, s: usize, out: &mut [f32]) {
        let (o, a) = out.split_at_mut(self.obs_dim());
        self.rules.write_obs(t, s, self.encoding, o);
        if self.prev_action {
            a.fill(0.0);
            if s > 0 {
                match self.rules.action_space() {
                    ActionSpace::Discrete(_) => a[t.actions[s - 1] as usize] = 1.0,
                    ActionSpace::Continuous(n) => {
                        a.copy_from_slice(&t.controls[(s - 1) * n..s * n]);
                    }
                }
            }
        }
    }

    /// Writes the input of slot `slot` of a running environment, whose previous actions are
    /// `prev` (None at the first step).
    pub fn write_live(
        &self,
        env: &dyn Environment,
        slot: usize,
        prev: Option<&Actions>,
        out: &mut [f32],
    ) {
        let (o, a) = out.split_at_mut(self.obs_dim());
        env.write_obs(slot, o);
        if self.prev_action {
            match prev {
                Some(p) => p.write_input(slot, a),
                None => a.fill(0.0),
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

/// The target action of every step of a batch.
#[derive(Clone, Debug, PartialEq)]
pub enum ActionTargets {
    /// Action indices `[batch, steps]` (0 where padded).
    Classes(Vec<usize>),
    /// Action vectors `[batch, steps, dim]` (zeros where padded).
    Vectors { dim: usize, values: Vec<f32> },
}

impl ActionTargets {
    /// The action index at flat position `at`; panics for continuous actions.
    pub fn class(&self, at: usize) -> usize {
        match self {
            ActionTargets::Classes(a) => a[at],
            ActionTargets::Vectors { .. } => panic!("continuous action targets have no class"),
        }
    }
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
    /// Target actions a_t.
    pub actions: ActionTargets,
    /// [batch, steps]: 1 for real steps, 0 for padding.
    pub mask: Vec<f32>,
    /// [batch, steps] the next-observation target after each action (the grid: the agent's
    /// next cell, the part of o_{t+1} that changes).
    pub next_obs: Vec<usize>,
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
        let space = spec.rules.action_space();
        let mut actions = vec![0; b * steps];
        let mut vectors = match space {
            ActionSpace::Continuous(n) => vec![0.0; b * steps * n],
            ActionSpace::Discrete(_) => Vec::new(),
        };
        let mut out = SeqBatch {
            batch: b,
            steps,
            input_dim: d,
            inputs: vec![0.0; b * steps * d],
            actions: ActionTargets::Classes(Vec::new()),
            mask: vec![0.0; b * steps],
            next_obs: vec![0; b * steps],
            subgoals: vec![0; b * steps],
            switches: vec![false; b * steps],
        };
        for (i, t) in trajs.iter().enumerate() {
            for s in 0..t.len() {
                let at = i * steps + s;
                spec.write_recorded(t, s, &mut out.inputs[at * d..(at + 1) * d]);
                match space {
                    ActionSpace::Discrete(_) => actions[at] = t.actions[s] as usize,
                    ActionSpace::Continuous(n) => vectors[at * n..(at + 1) * n]
                        .copy_from_slice(&t.controls[s * n..(s + 1) * n]),
                }
                out.mask[at] = 1.0;
                out.next_obs[at] = spec.rules.next_obs_class(t, s);
                out.subgoals[at] = t.subgoals[s];
                out.switches[at] = t.switches[s];
            }
        }
        out.actions = match space {
            ActionSpace::Discrete(_) => ActionTargets::Classes(actions),
            ActionSpace::Continuous(dim) => ActionTargets::Vectors {
                dim,
                values: vectors,
            },
        };
        out
    }

    /// The real steps of each sequence (a prefix of its row).
    pub fn lengths(&self) -> Vec<usize> {
        (0..self.batch).map(|r| self.length(r)).collect()
    }

    /// The real steps of sequence `r`.
    fn length(&self, r: usize) -> usize {
        let row = &self.mask[r * self.steps..(r + 1) * self.steps];
        row.iter().filter(|&&m| m > 0.0).count()
    }

    /// Number of real (unpadded) steps.
    pub fn real_steps(&self) -> usize {
        self.mask.iter().filter(|&&m| m > 0.0).count()
    }

    /// The sequences `rows` of the batch, in that order, padded to the longest of them (a row's
    /// real steps are a prefix of it, so dropping the batch's extra padding changes no real step),
    /// and to one step at least: a shard of empty sequences is one masked step, not a shape of 0.
    pub fn gather(&self, rows: &[usize]) -> SeqBatch {
        let steps = rows
            .iter()
            .map(|&r| self.length(r))
            .max()
            .unwrap_or(0)
            .max(1);
        let (from, d) = (self.steps, self.input_dim);
        SeqBatch {
            batch: rows.len(),
            steps,
            input_dim: d,
            inputs: pick_rows(&self.inputs, rows, from, steps, d),
            actions: match &self.actions {
                ActionTargets::Classes(a) => {
                    ActionTargets::Classes(pick_rows(a, rows, from, steps, 1))
                }
                ActionTargets::Vectors { dim, values } => ActionTargets::Vectors {
                    dim: *dim,
                    values: pick_rows(values, rows, from, steps, *dim),
                },
            },
            mask: pick_rows(&self.mask, rows, from, steps, 1),
            next_obs: pick_rows(&self.next_obs, rows, from, steps, 1),
            subgoals: pick_rows(&self.subgoals, rows, from, steps, 1),
            switches: pick_rows(&self.switches, rows, from, steps, 1),
        }
    }

    /// The batch cut into `n` shards (fewer when it has fewer sequences), each a set of sequences
    /// with its share of the real steps: a loss averaged over real steps is the share-weighted sum
    /// of the shards' losses (how [`crate::train`] shards a step). Each shard is padded only to its
    /// own longest sequence ([`SeqBatch::gather`]), so the shards are runs of the sequences sorted
    /// by length, cut where the largest shard's padded steps are fewest ([`balanced_cuts`]): the
    /// shards' work is even across threads and the padding the batch computed is mostly gone.
    pub fn shards(&self, n: usize) -> Vec<(Vec<usize>, f32)> {
        let lengths = self.lengths();
        let total = lengths.iter().sum::<usize>().max(1) as f32;
        let mut order: Vec<usize> = (0..self.batch).collect();
        order.sort_by_key(|&r| lengths[r]);
        let sorted: Vec<usize> = order.iter().map(|&r| lengths[r]).collect();
        let cuts = balanced_cuts(&sorted, n);
        cuts.windows(2)
            .map(|w| {
                let rows = order[w[0]..w[1]].to_vec();
                let real: usize = rows.iter().map(|&r| lengths[r]).sum();
                (rows, real as f32 / total)
            })
            .collect()
    }
}

/// Rows `rows` of a `[batch, from, per]` array, each cut (or zero-padded) to `to` steps.
pub fn pick_rows<T: Copy + Default>(
    values: &[T],
    rows: &[usize],
    from: usize,
    to: usize,
    per: usize,
) -> Vec<T> {
    let keep = from.min(to) * per;
    let mut out = vec![T::default(); rows.len() * to * per];
    for (dst, &r) in out.chunks_mut((to * per).max(1)).zip(rows) {
        dst[..keep].copy_from_slice(&values[r * from * per..r * from * per + keep]);
    }
    out
}

/// Cut points `0 = c_0 < c_1 < … < c_n = len` of ascending `lengths` into `n` runs, a run
/// `c_{k−1}..c_k` costing its padded steps (c_k − c_{k−1}) · lengths[c_k − 1]: the cut whose
/// costliest run is cheapest (threads finish together), and of those the one with the fewest
/// padded steps in all. Two exact dynamic programs over the prefixes, O(n · len²).
pub fn balanced_cuts(lengths: &[usize], n: usize) -> Vec<usize> {
    let len = lengths.len();
    if len == 0 {
        return vec![0, 0];
    }
    let n = n.clamp(1, len);
    let cost = |a: usize, b: usize| (b - a) * lengths[b - 1];
    // best[k][i]: the least value of the first i lengths in k runs, by `join` (which combines a
    // prefix's value with the next run's cost), and from[k][i] the start of its last run.
    let solve = |join: &dyn Fn(usize, usize) -> usize, cap: usize| {
        let none = usize::MAX;
        let mut best = vec![vec![none; len + 1]; n + 1];
        let mut from = vec![vec![0; len + 1]; n + 1];
        best[0][0] = 0;
        for k in 1..=n {
            for i in k..=len {
                for j in k - 1..i {
                    let c = cost(j, i);
                    if best[k - 1][j] == none || c > cap {
                        continue;
                    }
                    let v = join(best[k - 1][j], c);
                    if v < best[k][i] {
                        best[k][i] = v;
                        from[k][i] = j;
                    }
                }
            }
        }
        (best[n][len], from)
    };
    let (largest, _) = solve(&|prefix, c| prefix.max(c), usize::MAX);
    let (_, from) = solve(&|prefix, c| prefix + c, largest);
    let mut cuts = vec![len];
    for k in (1..=n).rev() {
        cuts.push(from[k][cuts[cuts.len() - 1]]);
    }
    cuts.reverse();
    cuts
}

/// Endless seeded minibatches of whole trajectories of a dataset (what every objective trains on).
pub struct Minibatches<'a> {
    data: &'a Dataset,
    input: InputSpec,
    sampler: Sampler,
    size: usize,
}

impl<'a> Minibatches<'a> {
    /// Batches of `size` trajectories drawn from `indices` of `data` with the stream `seed`.
    pub fn new(
        data: &'a Dataset,
        input: InputSpec,
        indices: Vec<usize>,
        size: usize,
        seed: u64,
    ) -> Minibatches<'a> {
        Minibatches {
            data,
            input,
            sampler: Sampler::new(indices, seed),
            size,
        }
    }

    /// The next batch.
    pub fn next_batch(&mut self) -> SeqBatch {
        SeqBatch::new(
            self.data,
            &self.sampler.next_indices(self.size),
            &self.input,
        )
    }

    /// The trajectories `indices` (a held-out set) in batches of this size, in order, each
    /// built the way training batches are when the iterator reaches it.
    pub fn batches_of<'b>(&'b self, indices: &'b [usize]) -> impl Iterator<Item = SeqBatch> + 'b {
        indices
            .chunks(self.size.max(1))
            .map(|c| SeqBatch::new(self.data, c, &self.input))
    }

    /// Draws the next batch's trajectories without building it; returns the batch's shape
    /// (trajectories, padded steps), which is all the batch's own random draws depend on.
    pub fn skip(&mut self) -> (usize, usize) {
        let indices = self.sampler.next_indices(self.size);
        let steps = indices
            .iter()
            .map(|&i| self.data.trajectories[i].len())
            .max()
            .unwrap_or(0);
        (indices.len(), steps)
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
