//! The lower rate–distortion frontier of a set of metacontroller runs (Fig. 7, App. C.6;
//! docs/frontier.md): one point (x, y) per run, x = distortion (action NLL per step), y = rate
//! (KL per step, nats). The frontier is the greatest non-increasing convex function on or below
//! every point — the lower-left convex hull — fitted by a linear program solved with clarabel.
//!
//! **The program.** Sort the distinct x values x_1 < … < x_n; where several points share an x,
//! only the smallest y there, y_i, constrains. With variables f_1..f_n (the frontier at x_i):
//!
//! ```text
//! maximise   Σ_i f_i                      (= minimise −Σ f_i, or the total gap Σ (y_i − f_i))
//! subject to f_i ≤ y_i                                                    i = 1..n
//!            (f_{i+1} − f_i)/(x_{i+1} − x_i) − (f_i − f_{i−1})/(x_i − x_{i−1}) ≥ 0   i = 2..n−1
//!            f_n − f_{n−1} ≤ 0                                            (s_{n−1} ≤ 0)
//! ```
//!
//! Slopes non-decreasing (convexity) and the last one ≤ 0 make every slope ≤ 0. Each convexity
//! row is passed to the solver multiplied by the positive (x_i − x_{i−1})(x_{i+1} − x_i) /
//! (x_{i+1} − x_{i−1}), i.e. as f_i ≤ (1−λ_i) f_{i−1} + λ_i f_{i+1}, λ_i = (x_i − x_{i−1}) /
//! (x_{i+1} − x_{i−1}): the same constraint, coefficients in [−1, 1]. x and y are mapped to
//! [0, 1] before solving.
//!
//! The feasible f are closed under the pointwise maximum, so the program has a greatest feasible
//! point; maximising a positive sum finds it, and it is the hull (docs/frontier.md, "Why an LP
//! gives the hull").
//!
//! **From the solution to knots.** A knot is an x_i where the solution's slope changes by more
//! than [`KINK_TOL`] (relative, in unit scale), plus the two ends: the leftmost point and the
//! leftmost minimum-rate point. A knot's value is snapped to its point's y (a kink of the hull
//! only happens where it touches a point, so a candidate more than [`SNAP_TOL`] below its point is
//! solver noise and is dropped). Snapped knots whose slope change is at most [`KINK_TOL`] (points
//! on a segment that noise made look like corners) are dropped. The frontier is then checked against every point with the exact
//! arithmetic of [`Frontier::eval`]: a point the frontier passes above is made a knot, so
//! `eval(x) ≤ y` holds for every input point with no tolerance (docs/frontier.md, "From the
//! solution to knots: snapping").
//!
//! **Right of the minimum-rate point** the frontier is flat (slope 0): points there lie on or above
//! it and never make a knot; it is `eval`'s constant extension past the last knot.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT::NonnegativeConeT,
};

/// Relative slope change (in unit scale) above which the solution has a kink at an x_i: a
/// change s_right − s_left counts when it exceeds `KINK_TOL · max(1, |s_left|, |s_right|)`, the 1
/// being the frontier's overall slope (y range / x range). Well above the solver's 1e-8 accuracy
/// over typical spacings, far below any kink worth reading (docs/frontier.md, "From the solution
/// to knots: snapping").
pub const KINK_TOL: f64 = 1e-6;

/// How far (in unit scale, a fraction of the y range) the solution may sit below a point for
/// that point to count as touched (the hull's value there is taken to be the point's y).
pub const SNAP_TOL: f64 = 1e-6;

/// Relative slack of [`Frontier::tangent`]'s `inside` test at the ends of the α range.
pub const ALPHA_TOL: f64 = 1e-9;

/// A non-increasing convex piecewise-linear function: the lower rate–distortion frontier.
///
/// `knots` holds (x, f(x)) with x strictly increasing and f strictly decreasing (every segment
/// slopes down; a flat stretch is the constant extension right of the last knot). [`fit`] always
/// returns at least one knot, each one an input point.
#[derive(Clone, Debug, PartialEq)]
pub struct Frontier {
    pub knots: Vec<(f64, f64)>,
}

/// An interior knot and its slope discontinuity: the frontier turns from slope `left` to `right`
/// at (`x`, `y`), and `jump = right − left > 0`. On Fig. 7 the largest one is the "horizontal
/// gap" between subgoal-aligned solutions and the lower-rate ones (docs/frontier.md).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Kink {
    pub x: f64,
    pub y: f64,
    pub left: f64,
    pub right: f64,
    pub jump: f64,
}

/// Whether a run trained with weight `alpha` sits where the frontier says it should.
///
/// The paper's reading (Alemi et al. 2018 framing): minimising D + α R puts the solution where the
/// frontier's slope dR/dD = −1/α. At the run's x the lines tangent to the frontier have slopes in
/// [`slope_left`, `slope_right`] (one slope between knots, a range at a knot), so the α whose
/// optimum this point is are [`alpha_lo`, `alpha_hi`] = [−1/slope_left, −1/slope_right], with
/// −1/−∞ = 0 and −1/0 = +∞ (−1/s increases with s, so the order is kept).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tangent {
    /// The run's α.
    pub alpha: f64,
    /// The run's distortion (the point is projected onto the frontier at this x).
    pub x: f64,
    pub slope_left: f64,
    pub slope_right: f64,
    pub alpha_lo: f64,
    pub alpha_hi: f64,
    /// `alpha` in [alpha_lo, alpha_hi], each end widened by [`ALPHA_TOL`] relative. α = 0 is
    /// inside only when alpha_lo = 0.
    pub inside: bool,
    /// 0 when inside, else |log10(alpha / nearest end)|, in decades; +∞ for α = 0 outside (or an
    /// end at 0 or +∞); NaN for a negative or NaN α.
    pub log10_deviation: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum FrontierError {
    #[error("no points to fit a frontier to: pass at least one (distortion, rate) run")]
    Empty,
    #[error(
        "point {index} is ({x}, {y}), not finite: drop or fix the run whose NLL or KL diverged \
         before fitting the frontier"
    )]
    NonFinite { index: usize, x: f64, y: f64 },
    #[error(
        "the frontier program was not solved ({0}); it is always feasible and bounded, so this \
         is a numerical failure: report it with the points"
    )]
    Solver(String),
}

impl Frontier {
    /// f(x): linear between knots, exactly the knot's value at a knot, constant f(x_last) right
    /// of the last knot, and left of the first knot the first segment extended — or +∞ when there
    /// is a single knot (nothing is known left of the leftmost run, and +∞ keeps f ≤ y vacuous).
    /// NaN for a NaN x or no knots.
    pub fn eval(&self, x: f64) -> f64 {
        let k = &self.knots;
        if k.is_empty() || x.is_nan() {
            return f64::NAN;
        }
        if x < k[0].0 {
            return if k.len() == 1 {
                f64::INFINITY
            } else {
                on_segment(k[0], k[1], x)
            };
        }
        let i = k.partition_point(|&(xk, _)| xk <= x) - 1;
        if i + 1 == k.len() || k[i].0 == x {
            k[i].1
        } else {
            on_segment(k[i], k[i + 1], x)
        }
    }

    /// The slope of each segment (`knots.len() − 1` of them): non-decreasing, all ≤ 0 (< 0 from
    /// [`fit`]).
    pub fn slopes(&self) -> Vec<f64> {
        self.knots.windows(2).map(|w| slope(w[0], w[1])).collect()
    }

    /// (left, right) slope at knot `i`: −∞ left of the first knot (the frontier rises without
    /// bound there), 0 right of the last (the flat tail). Panics if `i` is not a knot.
    pub fn slopes_at(&self, i: usize) -> (f64, f64) {
        let k = &self.knots;
        assert!(i < k.len(), "knot {i} of a frontier with {} knots", k.len());
        let left = if i == 0 {
            f64::NEG_INFINITY
        } else {
            slope(k[i - 1], k[i])
        };
        let right = if i + 1 == k.len() {
            0.0
        } else {
            slope(k[i], k[i + 1])
        };
        (left, right)
    }

    /// The interior knot with the largest slope jump (right − left); the first on ties. None with
    /// fewer than 3 knots: the ends' outer slopes (−∞, 0) are conventions, not kinks.
    pub fn largest_kink(&self) -> Option<Kink> {
        (1..self.knots.len().saturating_sub(1))
            .map(|i| {
                let (left, right) = self.slopes_at(i);
                let (x, y) = self.knots[i];
                Kink {
                    x,
                    y,
                    left,
                    right,
                    jump: right - left,
                }
            })
            .fold(None, |best: Option<Kink>, k| match best {
                Some(b) if b.jump >= k.jump => Some(b),
                _ => Some(k),
            })
    }

    /// The tangent check of a run at distortion `x` trained with weight `alpha` (see [`Tangent`]).
    /// `x` is matched to a knot by exact equality (runs' x are the fitted points' x); between
    /// knots both slopes are that segment's, left of the first knot the first segment's (−∞ with a
    /// single knot), right of the last knot 0.
    pub fn tangent(&self, x: f64, alpha: f64) -> Tangent {
        let (slope_left, slope_right) = self.sides(x);
        let (alpha_lo, alpha_hi) = (alpha_of(slope_left), alpha_of(slope_right));
        let inside = alpha >= alpha_lo * (1.0 - ALPHA_TOL) && alpha <= alpha_hi * (1.0 + ALPHA_TOL);
        let log10_deviation = if inside {
            0.0
        } else if alpha < alpha_lo {
            (alpha / alpha_lo).log10().abs()
        } else if alpha > alpha_hi {
            (alpha / alpha_hi).log10().abs()
        } else {
            f64::NAN
        };
        Tangent {
            alpha,
            x,
            slope_left,
            slope_right,
            alpha_lo,
            alpha_hi,
            inside,
            log10_deviation,
        }
    }

    /// The (left, right) slopes of the frontier at `x`.
    fn sides(&self, x: f64) -> (f64, f64) {
        let k = &self.knots;
        if k.is_empty() || x.is_nan() {
            return (f64::NAN, f64::NAN);
        }
        if x < k[0].0 {
            let s = if k.len() == 1 {
                f64::NEG_INFINITY
            } else {
                slope(k[0], k[1])
            };
            return (s, s);
        }
        let i = k.partition_point(|&(xk, _)| xk <= x) - 1;
        if k[i].0 == x {
            self.slopes_at(i)
        } else if i + 1 == k.len() {
            (0.0, 0.0)
        } else {
            let s = slope(k[i], k[i + 1]);
            (s, s)
        }
    }
}

/// Fits the lower rate–distortion frontier of `points` = (distortion, rate) by the program in the
/// module doc (docs/frontier.md). One distinct x (one point, all points equal, points sharing an
/// x) gives a single knot at the lowest y; so does a leftmost point that also has the lowest rate.
pub fn fit(points: &[(f64, f64)]) -> Result<Frontier, FrontierError> {
    fit_reporting(points).map(|(frontier, _)| frontier)
}

/// What the repair pass (every point on or above the frontier) had to add to the solver's knots.
#[derive(Debug, Default)]
struct Repairs {
    /// Points made knots because the frontier passed above them.
    inserted: usize,
    /// Of those, points the solver had not touched (more than [`SNAP_TOL`] below): each would
    /// mean the solver's answer was not the hull.
    untouched: usize,
}

fn fit_reporting(points: &[(f64, f64)]) -> Result<(Frontier, Repairs), FrontierError> {
    if points.is_empty() {
        return Err(FrontierError::Empty);
    }
    if let Some((index, &(x, y))) = points
        .iter()
        .enumerate()
        .find(|(_, (x, y))| !(x.is_finite() && y.is_finite()))
    {
        return Err(FrontierError::NonFinite { index, x, y });
    }
    let pts = lowest_per_x(points);
    if pts.len() == 1 {
        return Ok((Frontier { knots: pts }, Repairs::default()));
    }
    let unit = Unit::of(&pts);
    let f = solve(&unit)?;
    let touched: Vec<bool> = (0..pts.len())
        .map(|i| unit.y[i] - f[i] <= SNAP_TOL)
        .collect();
    let knots = solver_knots(&unit, &f, &touched);
    let (knots, repairs) = repair(&pts, &knots, &touched);
    let frontier = Frontier {
        knots: knots.iter().map(|&i| pts[i]).collect(),
    };
    debug_assert!(frontier.knots.windows(2).all(|w| w[0].0 < w[1].0));
    debug_assert!(points.iter().all(|&(x, y)| frontier.eval(x) <= y));
    Ok((frontier, repairs))
}

/// The distinct x values in increasing order, each with the smallest y at it.
fn lowest_per_x(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut sorted = points.to_vec();
    // Finite by now, so partial_cmp is total (and −0 = +0 share an x).
    sorted.sort_by(|a, b| a.0.partial_cmp(&b.0).unwrap().then(a.1.total_cmp(&b.1)));
    sorted.dedup_by(|later, first| later.0 == first.0);
    sorted
}

/// The points mapped to unit scale, x and y each onto [0, 1] (y onto 0 when all equal), for the
/// solver's conditioning; `last` is the leftmost minimum-rate point, the frontier's last knot.
struct Unit {
    x: Vec<f64>,
    y: Vec<f64>,
    last: usize,
}

impl Unit {
    fn of(pts: &[(f64, f64)]) -> Unit {
        let (x0, x1) = (pts[0].0, pts[pts.len() - 1].0);
        let lo = pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let hi = pts.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        let span = if hi > lo { hi - lo } else { 1.0 };
        Unit {
            x: pts.iter().map(|p| (p.0 - x0) / (x1 - x0)).collect(),
            y: pts.iter().map(|p| (p.1 - lo) / span).collect(),
            last: pts.iter().position(|p| p.1 == lo).unwrap(),
        }
    }
}

/// Solves the program (module doc) on unit-scale points: clarabel's form is min ½fᵀPf + qᵀf
/// subject to Af + s = b, s ≥ 0, i.e. Af ≤ b, with P = 0 and q = −1.
fn solve(u: &Unit) -> Result<Vec<f64>, FrontierError> {
    let n = u.x.len();
    let (mut rows, mut cols, mut vals, mut b) = (vec![], vec![], vec![], vec![]);
    let mut row = |entries: &[(usize, f64)], rhs: f64| {
        for &(c, v) in entries {
            rows.push(b.len());
            cols.push(c);
            vals.push(v);
        }
        b.push(rhs);
    };
    for i in 0..n {
        row(&[(i, 1.0)], u.y[i]); // f_i ≤ y_i
    }
    for i in 1..n - 1 {
        // Convexity as f_i − (1−λ) f_{i−1} − λ f_{i+1} ≤ 0 (the slope form times a positive).
        let lambda = (u.x[i] - u.x[i - 1]) / (u.x[i + 1] - u.x[i - 1]);
        row(&[(i - 1, -(1.0 - lambda)), (i, 1.0), (i + 1, -lambda)], 0.0);
    }
    row(&[(n - 2, -1.0), (n - 1, 1.0)], 0.0); // s_{n−1} ≤ 0
    let m = b.len();
    let a = CscMatrix::new_from_triplets(m, n, rows, cols, vals);
    let p = CscMatrix::zeros((n, n));
    let q = vec![-1.0; n];
    // Dense clusters of nearly equal x can leave the last digits of the duality gap out of reach
    // (a real one reached 2.8e-8, then wandered until the iteration limit), so a failed solve is
    // retried at a looser tolerance; snapping and the repair pass absorb the difference.
    let mut failures = vec![];
    for tol in SOLVER_TOLERANCES {
        let settings = DefaultSettings {
            verbose: false,
            tol_gap_abs: tol,
            tol_gap_rel: tol,
            tol_feas: tol,
            ..DefaultSettings::default()
        };
        let mut solver = DefaultSolver::new(&p, &q, &a, &b, &[NonnegativeConeT(m)], settings)
            .map_err(|e| FrontierError::Solver(e.to_string()))?;
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {
                return Ok(solver.solution.x.clone());
            }
            status => failures.push(format!("{status:?} at tolerance {tol:e}")),
        }
    }
    Err(FrontierError::Solver(failures.join(", ")))
}

/// The solver's gap and feasibility tolerances, tried in turn: clarabel's default 1e-8, then
/// looser ones that stay below [`SNAP_TOL`] and [`KINK_TOL`].
const SOLVER_TOLERANCES: [f64; 3] = [1e-8, 1e-7, 2.5e-7];

/// Knot indices from the solution `f` (unit scale): the first point, the interior points up to
/// `last` where the slope of `f` changes by more than [`KINK_TOL`] and that the solution touches,
/// and `last`. Then, on the snapped values (the points' own y), knots whose slope change is at
/// most [`KINK_TOL`] — noise around points lying on a segment — are dropped, smallest first.
fn solver_knots(u: &Unit, f: &[f64], touched: &[bool]) -> Vec<usize> {
    let s = |i: usize, j: usize, v: &[f64]| (v[j] - v[i]) / (u.x[j] - u.x[i]);
    let mut knots = vec![0];
    knots.extend((1..u.last).filter(|&i| touched[i] && is_kink(s(i - 1, i, f), s(i, i + 1, f))));
    if u.last > 0 {
        knots.push(u.last);
    }
    loop {
        let change = |k: usize| {
            let (l, r) = (
                s(knots[k - 1], knots[k], &u.y),
                s(knots[k], knots[k + 1], &u.y),
            );
            (r - l) / l.abs().max(r.abs()).max(1.0)
        };
        let weakest = (1..knots.len().saturating_sub(1))
            .map(|k| (k, change(k)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match weakest {
            Some((k, c)) if c <= KINK_TOL => {
                knots.remove(k);
            }
            _ => return knots,
        }
    }
}

/// Whether the slope changing from `left` to `right` (unit scale) is a kink (see [`KINK_TOL`]).
fn is_kink(left: f64, right: f64) -> bool {
    right - left > KINK_TOL * left.abs().max(right.abs()).max(1.0)
}

/// Makes every point lie on or above the frontier, exactly as [`Frontier::eval`] computes it: on
/// each segment, the point furthest below it (if any) becomes a knot, and both halves are checked
/// again. The furthest point below a chord is a hull vertex, so this keeps the hull.
fn repair(pts: &[(f64, f64)], knots: &[usize], touched: &[bool]) -> (Vec<usize>, Repairs) {
    fn refine(
        pts: &[(f64, f64)],
        (a, b): (usize, usize),
        touched: &[bool],
        out: &mut Vec<usize>,
        r: &mut Repairs,
    ) {
        let mut worst = None;
        let mut gap = 0.0;
        for j in a + 1..b {
            let above = on_segment(pts[a], pts[b], pts[j].0) - pts[j].1;
            if above > gap {
                (worst, gap) = (Some(j), above);
            }
        }
        match worst {
            Some(j) => {
                r.inserted += 1;
                r.untouched += usize::from(!touched[j]);
                refine(pts, (a, j), touched, out, r);
                refine(pts, (j, b), touched, out, r);
            }
            None => out.push(b),
        }
    }
    let mut out = vec![knots[0]];
    let mut repairs = Repairs::default();
    for w in knots.windows(2) {
        refine(pts, (w[0], w[1]), touched, &mut out, &mut repairs);
    }
    (out, repairs)
}

/// The slope of the segment from `a` to `b`.
fn slope(a: (f64, f64), b: (f64, f64)) -> f64 {
    (b.1 - a.1) / (b.0 - a.0)
}

/// The segment from `a` to `b` at `x`: the one formula [`Frontier::eval`] and [`repair`] share,
/// so that the repair's check is the evaluation's.
fn on_segment(a: (f64, f64), b: (f64, f64), x: f64) -> f64 {
    a.1 + slope(a, b) * (x - a.0)
}

/// The α whose optimum has tangent slope `s`: −1/s, with −1/0 = +∞ for either sign of zero.
fn alpha_of(s: f64) -> f64 {
    if s == 0.0 { f64::INFINITY } else { -1.0 / s }
}

#[cfg(test)]
mod tests {
    //! The repair pass can hide a wrong solver answer (it would rebuild the hull alone), so these
    //! check the solver's knots themselves.
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn cloud(seed: u64, n: usize) -> Vec<(f64, f64)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let x: f64 = rng.random_range(0.05..3.0);
                (x, 1.0 / x + rng.random_range(0.0..2.0))
            })
            .collect()
    }

    #[test]
    fn the_solver_alone_finds_the_hull_on_random_clouds() {
        for seed in 0..20 {
            let points = cloud(seed, 10 + 5 * seed as usize);
            let (frontier, repairs) = fit_reporting(&points).unwrap();
            assert!(frontier.knots.len() >= 2, "seed {seed}");
            assert_eq!(
                repairs.untouched, 0,
                "seed {seed}: the solver missed the hull"
            );
            assert_eq!(repairs.inserted, 0, "seed {seed}: {repairs:?}");
        }
    }

    #[test]
    fn the_solver_alone_finds_the_hull_with_clustered_x() {
        // Pairs of x values 1e-7 apart: badly conditioned slopes, unit-scale coefficients.
        let mut points = vec![];
        for i in 0..15 {
            let x = 0.2 * (i + 1) as f64;
            points.push((x, 1.0 / x + 0.01 * (i % 3) as f64));
            points.push((x + 1e-7, 1.0 / x + 0.3));
        }
        let (_, repairs) = fit_reporting(&points).unwrap();
        assert_eq!(repairs.untouched, 0, "{repairs:?}");
    }

    #[test]
    fn alpha_of_maps_the_ends() {
        assert_eq!(alpha_of(f64::NEG_INFINITY), 0.0);
        assert_eq!(alpha_of(0.0), f64::INFINITY);
        assert_eq!(alpha_of(-0.0), f64::INFINITY);
        assert_eq!(alpha_of(-4.0), 0.25);
    }
}
