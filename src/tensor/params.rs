//! The named parameter store: every trainable (or frozen) weight of a model, by PyTorch-style
//! name (`blocks.0.attn.qkv.weight`), with seeded initialisers.
//!
//! Linear weights are stored `[out, in]` like `torch.nn.Linear`, so checkpoints read naturally in
//! PyTorch. A frozen parameter is still read by the tape, but the tape never computes its gradient.

use std::collections::HashMap;

use rand::Rng;

use super::shape::Shape;

/// Index of a parameter in its [`ParamStore`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ParamId(pub(crate) usize);

impl ParamId {
    /// Position in the store (insertion order).
    pub fn index(self) -> usize {
        self.0
    }
}

/// How fan is counted for variance scaling (Haiku/JAX `VarianceScaling` modes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FanMode {
    /// Input features: the last dimension of a `[out, in]` weight.
    In,
    /// Output features: the product of all but the last dimension.
    Out,
    /// Mean of the two.
    Avg,
}

/// A seeded initialiser.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// Every element equal to this value (0 for biases, 1 for layer-norm gains).
    Constant(f32),
    /// Normal with this standard deviation.
    Normal(f32),
    /// Uniform on `[lo, hi)`.
    Uniform(f32, f32),
    /// Truncated normal (±2σ) with variance `scale / fan`, as Haiku's default `VarianceScaling`
    /// (the paper uses scale 0.1 for every initialiser).
    VarianceScaling {
        /// Variance scale.
        scale: f32,
        /// Which fan divides the scale.
        mode: FanMode,
    },
}

impl Init {
    /// Variance scaling with fan-in, the paper's initialiser at `scale` (0.1 in the paper).
    pub fn fan_in(scale: f32) -> Self {
        Init::VarianceScaling {
            scale,
            mode: FanMode::In,
        }
    }

    /// Fills `out` (a tensor of `shape`) from `rng`.
    pub fn fill(&self, out: &mut [f32], shape: &Shape, rng: &mut impl Rng) {
        match *self {
            Init::Constant(c) => out.fill(c),
            Init::Normal(std) => out.iter_mut().for_each(|x| *x = std * normal(rng)),
            Init::Uniform(lo, hi) => out
                .iter_mut()
                .for_each(|x| *x = lo + (hi - lo) * rng.random::<f32>()),
            Init::VarianceScaling { scale, mode } => {
                let fan_in = shape.last() as f32;
                let fan_out = shape.rows() as f32;
                let fan = match mode {
                    FanMode::In => fan_in,
                    FanMode::Out => fan_out,
                    FanMode::Avg => 0.5 * (fan_in + fan_out),
                };
                // Std of a unit normal truncated to ±2 is 0.8796; divide it out as Haiku does.
                let std = (scale / fan.max(1.0)).sqrt() / 0.879_625_7;
                for x in out.iter_mut() {
                    *x = std
                        * loop {
                            let z = normal(rng);
                            if z.abs() <= 2.0 {
                                break z;
                            }
                        };
                }
            }
        }
    }
}

/// A standard normal draw (Box–Muller).
pub fn normal(rng: &mut impl Rng) -> f32 {
    let u1 = 1.0 - rng.random::<f64>();
    let u2 = rng.random::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// One named parameter.
#[derive(Clone, Debug)]
pub struct Param {
    /// PyTorch-style dotted name.
    pub name: String,
    /// Shape.
    pub shape: Shape,
    /// Row-major values.
    pub value: Vec<f32>,
    /// Frozen parameters get no gradient and are left alone by the optimiser.
    pub frozen: bool,
}

/// Errors of the parameter store.
#[derive(Debug, thiserror::Error)]
pub enum ParamError {
    /// A second parameter with an existing name.
    #[error("parameter `{0}` already exists")]
    Duplicate(String),
    /// A lookup of a name that does not exist.
    #[error("no parameter named `{0}`")]
    Missing(String),
}

/// Named parameters in insertion order.
#[derive(Clone, Debug, Default)]
pub struct ParamStore {
    params: Vec<Param>,
    by_name: HashMap<String, ParamId>,
}

impl ParamStore {
    /// An empty store.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a parameter initialised by `init` from `rng`.
    pub fn add(
        &mut self,
        name: &str,
        shape: impl Into<Shape>,
        init: Init,
        rng: &mut impl Rng,
    ) -> Result<ParamId, ParamError> {
        let shape = shape.into();
        let mut value = vec![0.0; shape.numel()];
        init.fill(&mut value, &shape, rng);
        self.insert(name, shape, value)
    }

    /// Adds a parameter with the given values.
    pub fn insert(
        &mut self,
        name: &str,
        shape: impl Into<Shape>,
        value: Vec<f32>,
    ) -> Result<ParamId, ParamError> {
        let shape = shape.into();
        assert_eq!(
            value.len(),
            shape.numel(),
            "parameter `{name}`: {shape:?} needs {} values",
            shape.numel()
        );
        if self.by_name.contains_key(name) {
            return Err(ParamError::Duplicate(name.to_owned()));
        }
        let id = ParamId(self.params.len());
        self.params.push(Param {
            name: name.to_owned(),
            shape,
            value,
            frozen: false,
        });
        self.by_name.insert(name.to_owned(), id);
        Ok(id)
    }

    /// The parameter called `name`.
    pub fn id(&self, name: &str) -> Result<ParamId, ParamError> {
        self.by_name
            .get(name)
            .copied()
            .ok_or_else(|| ParamError::Missing(name.to_owned()))
    }

    /// The parameter `id`.
    pub fn get(&self, id: ParamId) -> &Param {
        &self.params[id.0]
    }

    /// The values of `id`.
    pub fn value(&self, id: ParamId) -> &[f32] {
        &self.params[id.0].value
    }

    /// Mutable values of `id`.
    pub fn value_mut(&mut self, id: ParamId) -> &mut [f32] {
        &mut self.params[id.0].value
    }

    /// Freezes or unfreezes `id`.
    pub fn set_frozen(&mut self, id: ParamId, frozen: bool) {
        self.params[id.0].frozen = frozen;
    }

    /// Freezes or unfreezes every parameter whose name starts with `prefix`; returns how many.
    pub fn set_frozen_prefix(&mut self, prefix: &str, frozen: bool) -> usize {
        let mut n = 0;
        for p in self
            .params
            .iter_mut()
            .filter(|p| p.name.starts_with(prefix))
        {
            p.frozen = frozen;
            n += 1;
        }
        n
    }

    /// Whether `id` is frozen.
    pub fn is_frozen(&self, id: ParamId) -> bool {
        self.params[id.0].frozen
    }

    /// All parameters with their ids, in insertion order.
    pub fn iter(&self) -> impl Iterator<Item = (ParamId, &Param)> {
        self.params.iter().enumerate().map(|(i, p)| (ParamId(i), p))
    }

    /// Number of parameters (tensors).
    pub fn len(&self) -> usize {
        self.params.len()
    }

    /// Whether the store is empty.
    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// Total number of scalar values.
    pub fn numel(&self) -> usize {
        self.params.iter().map(|p| p.value.len()).sum()
    }
}

/// Gradients of one backward pass, by parameter; frozen parameters (and parameters the loss does
/// not depend on) have none.
#[derive(Debug, Default)]
pub struct Grads {
    pub(crate) by_param: Vec<Option<super::pool::Buf>>,
}

impl Grads {
    /// The gradient of `id`, if one was computed.
    pub fn get(&self, id: ParamId) -> Option<&[f32]> {
        self.by_param.get(id.0).and_then(|g| g.as_deref())
    }

    /// Mutable gradient of `id`, if one was computed.
    pub fn get_mut(&mut self, id: ParamId) -> Option<&mut [f32]> {
        self.by_param.get_mut(id.0).and_then(|g| g.as_deref_mut())
    }

    /// Every computed gradient with its parameter.
    pub fn iter(&self) -> impl Iterator<Item = (ParamId, &[f32])> {
        self.by_param
            .iter()
            .enumerate()
            .filter_map(|(i, g)| g.as_deref().map(|g| (ParamId(i), g)))
    }

    /// Adds `other` (another backward pass over the same parameters) into these gradients: a
    /// parameter either pass left without one keeps the other's.
    pub fn add(&mut self, other: Grads) {
        if self.by_param.len() < other.by_param.len() {
            self.by_param.resize_with(other.by_param.len(), || None);
        }
        for (mine, theirs) in self.by_param.iter_mut().zip(other.by_param) {
            match (mine.as_deref_mut(), theirs) {
                (Some(a), Some(b)) => a.iter_mut().zip(b.iter()).for_each(|(a, b)| *a += b),
                (None, theirs) => *mine = theirs,
                (Some(_), None) => {}
            }
        }
    }

    /// Every computed gradient, mutably.
    pub fn iter_mut(&mut self) -> impl Iterator<Item = (ParamId, &mut [f32])> {
        self.by_param
            .iter_mut()
            .enumerate()
            .filter_map(|(i, g)| g.as_deref_mut().map(|g| (ParamId(i), g)))
    }
}
