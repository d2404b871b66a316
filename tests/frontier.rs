//! The rate–distortion frontier (docs/frontier.md): recovery of a known frontier, the hull's
//! invariants on random clouds against an independent monotone-chain hull, the planted kink, the
//! tangent check's −1/α reading, and degenerate inputs.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tempo::analysis::frontier::{Frontier, FrontierError, fit};

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * a.abs().max(b.abs()).max(1e-300)
}

/// A known frontier: knots (0, 4), (1/4, 2), (1/2, 1), (1, 1/2), (2, 1/4), slopes −8, −4, −1,
/// −1/4. All dyadic, so points sampled on a segment are exactly on it.
fn known() -> Frontier {
    Frontier {
        knots: vec![(0.0, 4.0), (0.25, 2.0), (0.5, 1.0), (1.0, 0.5), (2.0, 0.25)],
    }
}

#[test]
fn fit_recovers_a_known_frontier_from_points_on_and_above_it() {
    let truth = known();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut points: Vec<(f64, f64)> = (0..=128)
        .map(|k| k as f64 / 64.0)
        .map(|x| (x, truth.eval(x)))
        .collect();
    for _ in 0..200 {
        let x: f64 = rng.random_range(0.0..2.0);
        points.push((x, truth.eval(x) + rng.random_range(1e-3..1.0)));
    }
    // Right of the minimum-rate point: dominated, on the flat tail or above it.
    points.extend([(2.5, 0.3), (3.0, 0.25), (4.0, 0.9)]);
    let fitted = fit(&points).unwrap();
    assert_eq!(fitted.knots.len(), truth.knots.len(), "{:?}", fitted.knots);
    for (f, t) in fitted.knots.iter().zip(&truth.knots) {
        assert!(
            close(f.0, t.0, 1e-6) && close(f.1, t.1, 1e-6),
            "{f:?} vs {t:?}"
        );
    }
    for (f, t) in fitted.slopes().iter().zip(truth.slopes()) {
        assert!(close(*f, t, 1e-6), "slope {f} vs {t}");
    }
    assert_eq!(fitted.eval(3.5), 0.25, "flat right of the last knot");
    assert_eq!(fitted.slopes_at(4), (-0.25, 0.0));
}

/// Random clouds: a 1/x-shaped cloud with noise, some x repeated and some clustered 1e-9 apart.
fn cloud(seed: u64) -> Vec<(f64, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = 5 + (seed as usize * 7) % 60;
    let mut points: Vec<(f64, f64)> = (0..n)
        .map(|_| {
            let x: f64 = rng.random_range(0.1..5.0);
            (x, 2.0 / x + rng.random_range(0.0..1.5))
        })
        .collect();
    for i in 0..n / 5 {
        let (x, y) = points[i];
        points.push((x, y + rng.random_range(-0.5..0.5)));
        points.push((x + 1e-9, y + rng.random_range(-0.5..0.5)));
    }
    points
}

#[test]
fn the_fit_is_a_non_increasing_convex_minorant_through_input_points() {
    for seed in 0..16 {
        let points = cloud(seed);
        let f = fit(&points).unwrap();
        assert!(
            f.knots
                .windows(2)
                .all(|w| w[0].0 < w[1].0 && w[0].1 > w[1].1),
            "seed {seed}"
        );
        let s = f.slopes();
        assert!(s.iter().all(|&s| s <= 0.0), "seed {seed}: {s:?}");
        assert!(
            s.windows(2).all(|w| w[0] <= w[1]),
            "seed {seed}: not convex {s:?}"
        );
        for &(x, y) in &points {
            assert!(f.eval(x) <= y, "seed {seed}: f({x}) = {} > {y}", f.eval(x));
        }
        for k in &f.knots {
            assert!(
                points.contains(k),
                "seed {seed}: knot {k:?} is not an input point"
            );
        }
    }
}

/// The lower hull by Andrew's monotone chain, cut at its lowest vertex (the leftmost of equal
/// lowest ones): the non-increasing part.
fn monotone_chain(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut p = points.to_vec();
    p.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let cross = |o: (f64, f64), a: (f64, f64), b: (f64, f64)| {
        (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
    };
    let mut hull: Vec<(f64, f64)> = vec![];
    for &q in &p {
        while hull.len() >= 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0 {
            hull.pop();
        }
        hull.push(q);
    }
    hull.dedup_by(|b, a| a.0 == b.0); // a vertical first edge: keep the lower point
    let lowest = hull.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let cut = hull.iter().position(|p| p.1 == lowest).unwrap();
    hull.truncate(cut + 1);
    hull
}

#[test]
fn the_fit_equals_an_independent_monotone_chain_hull() {
    for seed in 100..116 {
        let points = cloud(seed);
        let f = fit(&points).unwrap();
        let hull = monotone_chain(&points);
        assert_eq!(f.knots, hull, "seed {seed}");
    }
}

#[test]
fn a_planted_kink_is_the_largest() {
    // y = 1 − 10 (x − 1) left of x = 1, y = 1 − 0.1 (x − 1) right of it, up to x = 5.
    let line = |x: f64| {
        if x < 1.0 {
            1.0 - 10.0 * (x - 1.0)
        } else {
            1.0 - 0.1 * (x - 1.0)
        }
    };
    let mut points = vec![(0.0, line(0.0)), (1.0, 1.0), (5.0, line(5.0))];
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..100 {
        let x: f64 = rng.random_range(0.0..5.0);
        points.push((x, line(x) + rng.random_range(0.01..2.0)));
    }
    let f = fit(&points).unwrap();
    let k = f.largest_kink().expect("three knots");
    assert_eq!((k.x, k.y), (1.0, 1.0), "{:?}", f.knots);
    assert!(
        close(k.left, -10.0, 1e-9) && close(k.right, -0.1, 1e-9),
        "{k:?}"
    );
    assert!(close(k.jump, 9.9, 1e-9), "{k:?}");
}

#[test]
fn tangent_reads_alpha_as_minus_one_over_the_slope() {
    // Slopes −8 then −1/2: the knot at x = 1 is optimal for α ∈ [1/8, 2].
    let f = Frontier {
        knots: vec![(0.0, 10.0), (1.0, 2.0), (3.0, 1.0)],
    };
    let t = f.tangent(1.0, 0.5); // −1/α = −2, strictly between −8 and −1/2
    assert_eq!((t.slope_left, t.slope_right), (-8.0, -0.5));
    assert_eq!((t.alpha_lo, t.alpha_hi), (0.125, 2.0));
    assert!(t.inside && t.log10_deviation == 0.0, "{t:?}");
    let t = f.tangent(1.0, 10.0); // above: log10(10 / 2)
    assert!(
        !t.inside && close(t.log10_deviation, 5f64.log10(), 1e-12),
        "{t:?}"
    );
    let t = f.tangent(1.0, 0.01); // below: |log10(0.01 / 0.125)| = log10(12.5)
    assert!(
        !t.inside && close(t.log10_deviation, 12.5f64.log10(), 1e-12),
        "{t:?}"
    );
    assert!(f.tangent(1.0, 2.0).inside, "the range's end is inside");
    let t = f.tangent(1.0, 0.0);
    assert!(!t.inside && t.log10_deviation == f64::INFINITY, "{t:?}");
    // Between knots one slope, one α; at the ends −∞ (α = 0) and 0 (α = +∞) close the range.
    let t = f.tangent(2.0, 20.0);
    assert_eq!((t.alpha_lo, t.alpha_hi), (2.0, 2.0));
    assert!(!t.inside && close(t.log10_deviation, 1.0, 1e-12), "{t:?}");
    let t = f.tangent(0.0, 0.0);
    assert_eq!((t.alpha_lo, t.alpha_hi), (0.0, 0.125));
    assert!(t.inside, "{t:?}");
    let t = f.tangent(3.0, 1e6);
    assert_eq!((t.alpha_lo, t.alpha_hi), (2.0, f64::INFINITY));
    assert!(t.inside, "{t:?}");
    let t = f.tangent(4.0, 1.0); // on the flat tail: no finite α
    assert!(!t.inside && t.log10_deviation == f64::INFINITY, "{t:?}");
    // eval: linear, the first segment extended to the left, flat to the right.
    assert_eq!(f.eval(0.5), 6.0);
    assert_eq!(f.eval(-1.0), 18.0);
    assert_eq!(f.eval(10.0), 1.0);
}

#[test]
fn degenerate_inputs_give_one_knot_or_a_clear_error() {
    let one = fit(&[(0.3, 2.0)]).unwrap();
    assert_eq!(one.knots, vec![(0.3, 2.0)]);
    assert!(one.slopes().is_empty() && one.largest_kink().is_none());
    assert_eq!(
        (one.eval(0.3), one.eval(9.0), one.eval(0.0)),
        (2.0, 2.0, f64::INFINITY)
    );
    assert!(
        one.tangent(0.3, 0.17).inside,
        "a lone point is optimal for every α"
    );

    assert_eq!(fit(&[(1.0, 1.0); 5]).unwrap().knots, vec![(1.0, 1.0)]);
    assert_eq!(
        fit(&[(1.0, 3.0), (1.0, 2.0)]).unwrap().knots,
        vec![(1.0, 2.0)]
    );
    // The leftmost point has the lowest rate: it dominates the rest.
    assert_eq!(
        fit(&[(0.0, 0.0), (1.0, 1.0), (2.0, 0.0)]).unwrap().knots,
        vec![(0.0, 0.0)]
    );
    assert_eq!(
        fit(&[(0.0, 1.0), (1.0, 1.0)]).unwrap().knots,
        vec![(0.0, 1.0)]
    );

    match fit(&[]) {
        Err(e @ FrontierError::Empty) => assert!(e.to_string().contains("at least one")),
        other => panic!("{other:?}"),
    }
    match fit(&[(0.0, 1.0), (1.0, 0.5), (f64::NAN, 0.2)]) {
        Err(e @ FrontierError::NonFinite { index: 2, .. }) => {
            assert!(e.to_string().contains("point 2"), "{e}")
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(
        fit(&[(0.0, f64::INFINITY)]),
        Err(FrontierError::NonFinite { index: 0, .. })
    ));
}

/// Eighteen (distortion, rate) points of real metacontroller runs (sweeps/ci-bases.toml, four
/// bases at α = 0.1): a dense cluster with two x values 3·10⁻⁶ apart, on which clarabel once
/// stopped at its iteration limit.
#[test]
fn a_dense_cluster_of_real_runs_is_fitted() {
    let points = [
        (0.22550674838696655, 0.45692539323588754),
        (0.2331566357530192, 0.46408570011652267),
        (0.2294542602195625, 0.4808712235225455),
        (0.20036662834757493, 0.42309385917854225),
        (0.21103546300429285, 0.4191817682401961),
        (0.20584518460699766, 0.4031982860049066),
        (0.22794987469765082, 0.4879931311472652),
        (0.2329414479506565, 0.45949179201873525),
        (0.21974656880344107, 0.4674274316952238),
        (0.20826504544556151, 0.41105808013488604),
        (0.20314458163490046, 0.4583721893233876),
        (0.21561119613800894, 0.4173644041262975),
        (0.20442829716262262, 0.45597325544628264),
        (0.21889180015193743, 0.4108662865031852),
        (0.21080145199620795, 0.4048539946897),
        (0.2082680589114223, 0.44159793527130303),
        (0.20870999081878056, 0.4680809935122922),
        (0.20653531551983467, 0.44950872097245465),
    ];
    let f = fit(&points).unwrap();
    assert_eq!(f.knots, monotone_chain(&points));
}
