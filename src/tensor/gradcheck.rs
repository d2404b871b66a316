//! Finite-difference gradient checks for the tape.
//!
//! For an op `y = f(x₁, …, x_k)` and a fixed random weighting `w`, the scalar `L = Σ w ⊙ y` is
//! accumulated in f64. For each input separately and several random directions `u`, the analytic
//! directional derivative `⟨∇_{x_i} L, u⟩` (one backward pass seeded with `w`) is compared with
//! the central difference `(L(x_i + εu) − L(x_i − εu)) / 2ε`. A directional check sees every
//! element of the gradient at once, so a zeroed or partly wrong backward gives a relative error
//! near 1, far above the tolerance; [`Check::numeric`] is reported so tests can also assert the
//! derivative they compare is not trivially zero.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::params::{ParamStore, normal};
use super::shape::Shape;
use super::tape::{Tape, Var};

/// Outcome of checking one input.
#[derive(Clone, Copy, Debug)]
pub struct Check {
    /// Largest `|analytic − numeric| / max(|analytic|, |numeric|)` over the directions.
    pub rel_err: f64,
    /// Smallest `|numeric|` over the directions.
    pub numeric: f64,
}

/// A differentiable input of a check: values and shape.
#[derive(Clone, Debug)]
pub struct Input {
    /// Row-major values.
    pub data: Vec<f32>,
    /// Shape.
    pub shape: Shape,
}

impl Input {
    /// Standard-normal values of `shape` from `seed`, multiplied by `scale` and shifted by `shift`.
    pub fn randn(shape: impl Into<Shape>, scale: f32, shift: f32, seed: u64) -> Self {
        let shape = shape.into();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let data = (0..shape.numel())
            .map(|_| shift + scale * normal(&mut rng))
            .collect();
        Self { data, shape }
    }
}

/// `Σ w ⊙ f(inputs)` in f64 on a fresh tape.
fn weighted(
    store: &ParamStore,
    inputs: &[Input],
    f: &dyn Fn(&mut Tape, &[Var]) -> Var,
    w: &[f32],
) -> f64 {
    let mut t = Tape::new(store);
    let vars: Vec<Var> = inputs
        .iter()
        .map(|i| t.leaf(&i.data, i.shape, true))
        .collect();
    let y = f(&mut t, &vars);
    t.value(y)
        .iter()
        .zip(w)
        .map(|(&a, &b)| f64::from(a) * f64::from(b))
        .sum()
}

/// Checks the gradient of `f` with respect to every input along `dirs` random directions with step
/// `eps` (relative to each input's RMS). `store` supplies any parameters `f` reads.
pub fn check(
    store: &ParamStore,
    inputs: &[Input],
    f: &dyn Fn(&mut Tape, &[Var]) -> Var,
    eps: f32,
    dirs: usize,
    seed: u64,
) -> Vec<Check> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // Analytic gradients, seeded with a random weighting of the output.
    let mut t = Tape::new(store);
    let vars: Vec<Var> = inputs
        .iter()
        .map(|i| t.leaf(&i.data, i.shape, true))
        .collect();
    let y = f(&mut t, &vars);
    let w: Vec<f32> = (0..t.shape(y).numel()).map(|_| normal(&mut rng)).collect();
    t.backward_seeded(y, &w);
    let grads: Vec<Vec<f32>> = vars
        .iter()
        .zip(inputs)
        .map(|(&v, i)| {
            t.grad(v)
                .map_or_else(|| vec![0.0; i.data.len()], <[f32]>::to_vec)
        })
        .collect();
    drop(t);
    inputs
        .iter()
        .enumerate()
        .map(|(k, inp)| {
            let rms = (inp.data.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>()
                / inp.data.len().max(1) as f64)
                .sqrt();
            let h = eps * rms.max(1e-2) as f32;
            let mut worst = Check {
                rel_err: 0.0,
                numeric: f64::INFINITY,
            };
            for _ in 0..dirs {
                let u: Vec<f32> = (0..inp.data.len()).map(|_| normal(&mut rng)).collect();
                let analytic: f64 = grads[k]
                    .iter()
                    .zip(&u)
                    .map(|(&g, &u)| f64::from(g) * f64::from(u))
                    .sum();
                let mut shifted = inputs.to_vec();
                let eval = |sign: f32, shifted: &mut Vec<Input>| {
                    for (x, (x0, du)) in shifted[k].data.iter_mut().zip(inp.data.iter().zip(&u)) {
                        *x = x0 + sign * h * du;
                    }
                    weighted(store, shifted, f, &w)
                };
                let numeric =
                    (eval(1.0, &mut shifted) - eval(-1.0, &mut shifted)) / (2.0 * f64::from(h));
                let denom = analytic.abs().max(numeric.abs()).max(1e-12);
                worst.rel_err = worst.rel_err.max((analytic - numeric).abs() / denom);
                worst.numeric = worst.numeric.min(numeric.abs());
            }
            worst
        })
        .collect()
}

/// Asserts every input of `f` passes [`check`] with relative error below `tol` and a numeric
/// derivative of at least `min_numeric` (so the check is not vacuous).
pub fn assert_grads(
    name: &str,
    store: &ParamStore,
    inputs: &[Input],
    f: &dyn Fn(&mut Tape, &[Var]) -> Var,
    tol: f64,
) {
    let res = check(store, inputs, f, 1e-2, 3, 0x5eed);
    for (k, c) in res.iter().enumerate() {
        assert!(
            c.rel_err < tol && c.numeric > 1e-4,
            "{name}: input {k} (shape {:?}): rel err {:.2e} (tol {tol:.0e}), |numeric| {:.2e}",
            inputs[k].shape,
            c.rel_err,
            c.numeric
        );
    }
}

/// [`check`] for the parameters of a model: each unfrozen parameter of `store` is perturbed on
/// its own along `dirs` random directions; `f` builds the model's output on a fresh tape.
pub fn check_params(
    store: &ParamStore,
    f: &dyn Fn(&mut Tape) -> Var,
    eps: f32,
    dirs: usize,
    seed: u64,
) -> Vec<(String, Check)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut t = Tape::new(store);
    let y = f(&mut t);
    let w: Vec<f32> = (0..t.shape(y).numel()).map(|_| normal(&mut rng)).collect();
    t.backward_seeded(y, &w);
    let grads = t.take_param_grads();
    drop(t);
    let eval = |s: &ParamStore| -> f64 {
        let mut t = Tape::new(s);
        let y = f(&mut t);
        t.value(y)
            .iter()
            .zip(&w)
            .map(|(&a, &b)| f64::from(a) * f64::from(b))
            .sum()
    };
    let mut out = Vec::new();
    for (id, p) in store.iter().filter(|(_, p)| !p.frozen) {
        let rms = (p.value.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>()
            / p.value.len() as f64)
            .sqrt();
        let h = eps * rms.max(1e-1) as f32;
        let mut worst = Check {
            rel_err: 0.0,
            numeric: f64::INFINITY,
        };
        for _ in 0..dirs {
            let u: Vec<f32> = (0..p.value.len()).map(|_| normal(&mut rng)).collect();
            let g = grads.get(id).unwrap_or(&[]);
            let analytic: f64 = g
                .iter()
                .zip(&u)
                .map(|(&g, &u)| f64::from(g) * f64::from(u))
                .sum();
            let mut shifted = store.clone();
            let mut at = |sign: f32| {
                for (x, (x0, du)) in shifted.value_mut(id).iter_mut().zip(p.value.iter().zip(&u)) {
                    *x = x0 + sign * h * du;
                }
                eval(&shifted)
            };
            let numeric = (at(1.0) - at(-1.0)) / (2.0 * f64::from(h));
            let denom = analytic.abs().max(numeric.abs()).max(1e-12);
            worst.rel_err = worst.rel_err.max((analytic - numeric).abs() / denom);
            worst.numeric = worst.numeric.min(numeric.abs());
        }
        out.push((p.name.clone(), worst));
    }
    out
}
