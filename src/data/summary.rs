//! Headline numbers of a dataset: what `tempo data` reports and `tempo inspect` prints.

use super::Dataset;
use crate::env::{Status, Trajectory};
use serde::Serialize;
use std::collections::BTreeMap;

/// Headline numbers of one dataset.
#[derive(Clone, Debug, Serialize)]
pub struct DatasetSummary {
    pub kind: &'static str,
    pub episodes: usize,
    pub steps: usize,
    pub mean_length: f64,
    pub max_length: usize,
    pub success_rate: f64,
    /// `KIND_rate` per failure kind of the environment (the grid: `wrong_colour_rate`).
    #[serde(flatten)]
    pub failure_rates: BTreeMap<String, f64>,
    pub truncated_rate: f64,
    /// Layouts rejected as blocked (some next colour unreachable).
    pub rejected_blocked: u64,
    /// Layouts rejected as too long for T.
    pub rejected_too_long: u64,
    pub seconds: f64,
    pub bytes: u64,
}

impl DatasetSummary {
    /// The summary of `d`, which took `seconds` to make and `bytes` on disk.
    pub fn of(d: &Dataset, seconds: f64, bytes: u64) -> Self {
        let n = d.trajectories.len().max(1) as f64;
        let rate = |o: Status| d.trajectories.iter().filter(|t| t.outcome == o).count() as f64 / n;
        DatasetSummary {
            kind: d.meta.kind.label(),
            episodes: d.trajectories.len(),
            steps: d.steps(),
            mean_length: d.steps() as f64 / n,
            max_length: d
                .trajectories
                .iter()
                .map(Trajectory::len)
                .max()
                .unwrap_or(0),
            success_rate: rate(Status::Success),
            failure_rates: d
                .meta
                .env
                .rules()
                .failure_kinds()
                .iter()
                .map(|k| (format!("{k}_rate"), rate(Status::Failed(k))))
                .collect(),
            truncated_rate: rate(Status::Truncated),
            rejected_blocked: d.meta.layouts.blocked,
            rejected_too_long: d.meta.layouts.too_long,
            seconds,
            bytes,
        }
    }
}

impl std::fmt::Display for DatasetSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:>2}: {} episodes, {} steps (mean {:.1}, max {}), success {:.3},{} \
             truncated {:.3}; layouts rejected: {} blocked, {} too long; {:.1} s, {:.1} MiB",
            self.kind,
            self.episodes,
            self.steps,
            self.mean_length,
            self.max_length,
            self.success_rate,
            self.failure_rates
                .iter()
                .map(|(k, r)| format!(" {} {r:.3},", k.trim_end_matches("_rate").replace('_', " ")))
                .collect::<String>(),
            self.truncated_rate,
            self.rejected_blocked,
            self.rejected_too_long,
            self.seconds,
            self.bytes as f64 / (1 << 20) as f64
        )
    }
}
