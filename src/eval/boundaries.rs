//! Do the metacontroller's switches line up with the ground-truth subgoal changes (§4, Fig. A3),
//! and are its codes reusable?
//!
//! Boundaries are steps t ≥ 1 at which a new segment starts: predicted where β_t > 0.5, true where
//! the ground-truth subgoal changes. Each true boundary is matched to at most one unmatched
//! predicted boundary within ±`tolerance` steps (nearest first); precision = matched / predicted,
//! recall = matched / true, micro-averaged over trajectories.

use serde::Serialize;

/// Matched, predicted and true boundary counts, summed over trajectories.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct BoundaryCounts {
    pub matched: usize,
    pub predicted: usize,
    pub truth: usize,
}

impl BoundaryCounts {
    /// Adds one trajectory's boundaries (step indices, each list sorted).
    pub fn add(&mut self, predicted: &[usize], truth: &[usize], tolerance: usize) {
        let mut used = vec![false; predicted.len()];
        for &g in truth {
            let best = predicted
                .iter()
                .enumerate()
                .filter(|&(i, &p)| !used[i] && p.abs_diff(g) <= tolerance)
                .min_by_key(|&(_, &p)| p.abs_diff(g));
            if let Some((i, _)) = best {
                used[i] = true;
                self.matched += 1;
            }
        }
        self.predicted += predicted.len();
        self.truth += truth.len();
    }

    /// matched / predicted (1 when nothing was predicted and nothing was true).
    pub fn precision(&self) -> f64 {
        ratio(self.matched, self.predicted, self.truth == 0)
    }

    /// matched / true (1 when there was nothing to find and nothing was predicted).
    pub fn recall(&self) -> f64 {
        ratio(self.matched, self.truth, self.predicted == 0)
    }

    /// Harmonic mean of precision and recall.
    pub fn f1(&self) -> f64 {
        let (p, r) = (self.precision(), self.recall());
        if p + r > 0.0 {
            2.0 * p * r / (p + r)
        } else {
            0.0
        }
    }
}

fn ratio(num: usize, den: usize, vacuous: bool) -> f64 {
    match den {
        0 if vacuous => 1.0,
        0 => 0.0,
        _ => num as f64 / den as f64,
    }
}

/// The mean code of each label `0..classes` over `(code, label)` pairs (`None` for a label that
/// never occurs).
pub fn centroids(codes: &[(Vec<f32>, u8)], classes: usize) -> Vec<Option<Vec<f64>>> {
    let dim = codes.first().map_or(0, |(z, _)| z.len());
    let mut sums = vec![vec![0.0f64; dim]; classes];
    let mut counts = vec![0usize; classes];
    for (z, g) in codes {
        counts[*g as usize] += 1;
        sums[*g as usize]
            .iter_mut()
            .zip(z)
            .for_each(|(s, &v)| *s += v as f64);
    }
    sums.into_iter()
        .zip(&counts)
        .map(|(s, &n)| (n > 0).then(|| s.into_iter().map(|v| v / n as f64).collect()))
        .collect()
}

/// Accuracy of a nearest-centroid classifier of the subgoal from codes: centroids from the
/// `(code, label)` pairs of `fit`, scored on `score`. Measures whether the same subgoal gets the
/// same code across trajectories.
pub fn nearest_centroid_accuracy(
    fit: &[(Vec<f32>, u8)],
    score: &[(Vec<f32>, u8)],
    classes: usize,
) -> f64 {
    if fit.is_empty() {
        return 0.0;
    }
    let centroids = centroids(fit, classes);
    let hits = score
        .iter()
        .filter(|(z, g)| {
            let dist = |c: &Vec<f64>| {
                z.iter()
                    .zip(c)
                    .map(|(&a, b)| (a as f64 - b).powi(2))
                    .sum::<f64>()
            };
            let best = centroids
                .iter()
                .enumerate()
                .filter_map(|(k, c)| c.as_ref().map(|c| (k, dist(c))))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(k, _)| k);
            best == Some(*g as usize)
        })
        .count();
    hits as f64 / score.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boundaries_match_within_tolerance_one_to_one() {
        let mut c = BoundaryCounts::default();
        c.add(&[5, 6, 20], &[6, 14], 2);
        assert_eq!(
            c,
            BoundaryCounts {
                matched: 1,
                predicted: 3,
                truth: 2
            }
        );
        assert!((c.precision() - 1.0 / 3.0).abs() < 1e-12);
        assert!((c.recall() - 0.5).abs() < 1e-12);
        let mut perfect = BoundaryCounts::default();
        perfect.add(&[10, 21], &[11, 20], 1);
        assert_eq!(perfect.f1(), 1.0);
        let mut none = BoundaryCounts::default();
        none.add(&[], &[4], 2);
        assert_eq!(
            (none.precision(), none.recall(), none.f1()),
            (0.0, 0.0, 0.0)
        );
    }

    #[test]
    fn centroids_recover_clustered_codes() {
        let fit = vec![
            (vec![0.0, 1.0], 0),
            (vec![0.1, 0.9], 0),
            (vec![1.0, 0.0], 1),
        ];
        let score = vec![
            (vec![0.05, 1.1], 0),
            (vec![0.9, -0.1], 1),
            (vec![0.0, 0.8], 1),
        ];
        assert!((nearest_centroid_accuracy(&fit, &score, 2) - 2.0 / 3.0).abs() < 1e-12);
    }
}
