//! Aggregation over seeds: per condition (a run's labels minus the seed), the median and the
//! 25th–75th percentiles of each metric, as the paper reports (docs/analysis.md,
//! "Aggregation"), or the mean ± population sd; rendered as Markdown and CSV.

use super::runs::{RunView, Sweep, number};
use crate::sweep::plan::Labels;
use std::collections::{BTreeMap, BTreeSet};
use toml::Value;

/// How a table states the spread over seeds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Spread {
    /// Median with the 25th and 75th percentiles (the paper's bands).
    Iqr,
    /// Mean ± population standard deviation.
    Sd,
}

/// A metric summarised over seeds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stat {
    pub n: usize,
    pub median: f64,
    pub q25: f64,
    pub q75: f64,
    pub mean: f64,
    pub sd: f64,
}

/// The q-quantile of sorted values by linear interpolation between order statistics (position
/// q·(n−1), numpy's default): the median of 1, 2, 4 is 2, its 25th percentile 1.5.
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

impl Stat {
    /// The summary of `values`; None when there is none. Non-finite values are an error of the
    /// caller's data, so they make the whole statistic NaN rather than being dropped quietly.
    pub fn of(values: &[f64]) -> Option<Stat> {
        if values.is_empty() {
            return None;
        }
        let n = values.len();
        if values.iter().any(|v| !v.is_finite()) {
            let nan = f64::NAN;
            return Some(Stat {
                n,
                median: nan,
                q25: nan,
                q75: nan,
                mean: nan,
                sd: nan,
            });
        }
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let mean = values.iter().sum::<f64>() / n as f64;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
        Some(Stat {
            n,
            median: quantile(&sorted, 0.5),
            q25: quantile(&sorted, 0.25),
            q75: quantile(&sorted, 0.75),
            mean,
            sd: var.sqrt(),
        })
    }

    /// The centre of `spread` (median or mean).
    pub fn centre(&self, spread: Spread) -> f64 {
        match spread {
            Spread::Iqr => self.median,
            Spread::Sd => self.mean,
        }
    }

    /// `0.999 [0.998, 0.999]` or `0.999 ± 0.001`; a single seed, or seeds that all agree, show
    /// the value alone.
    pub fn show(&self, spread: Spread) -> String {
        if self.n == 1 || self.sd == 0.0 {
            return fmt(self.median);
        }
        match spread {
            Spread::Iqr => format!(
                "{} [{}, {}]",
                fmt(self.median),
                fmt(self.q25),
                fmt(self.q75)
            ),
            Spread::Sd => format!("{} ± {}", fmt(self.mean), fmt(self.sd)),
        }
    }
}

/// Three significant digits, without exponents for the magnitudes tables show.
pub fn fmt(v: f64) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if a >= 100.0 && v.fract() == 0.0 {
        format!("{v:.0}")
    } else if a >= 100.0 {
        format!("{v:.1}")
    } else if a >= 1e-3 {
        format!("{v:.3}")
    } else {
        format!("{v:.2e}")
    }
}

/// A column of a table: a stage's metric by its summary path.
#[derive(Clone, Debug)]
pub struct Column {
    /// Header in the Markdown table.
    pub header: String,
    /// The stage whose job holds it.
    pub stage: String,
    /// Dotted path in the job's summary.
    pub path: String,
}

impl Column {
    /// `header` for `stage`'s metric at `path`.
    pub fn new(header: &str, stage: &str, path: &str) -> Column {
        Column {
            header: header.into(),
            stage: stage.into(),
            path: path.into(),
        }
    }

    /// Every numeric metric of the finished jobs, as `STAGE:PATH` columns in plan order (the
    /// index's metric columns).
    pub fn every(sweep: &Sweep) -> Vec<Column> {
        let mut out: Vec<Column> = Vec::new();
        for job in &sweep.plan.jobs {
            let Some(s) = sweep.summaries.get(&job.id) else {
                continue;
            };
            let mut scalars = Vec::new();
            crate::sweep::store::flatten_scalars(s, "", &mut scalars);
            for (path, v) in scalars {
                if v.is_number() && !out.iter().any(|c| c.stage == job.stage() && c.path == path) {
                    let header = format!("{}:{path}", job.stage());
                    out.push(Column::new(&header, job.stage(), &path));
                }
            }
        }
        out
    }
}

/// One condition's row: its name, the seeds it has, and each column's statistic.
#[derive(Clone)]
pub struct Row {
    pub condition: String,
    pub seeds: Vec<u64>,
    pub cells: Vec<Option<Stat>>,
}

/// Rows per condition, in the order the conditions first appear in the plan. A value counts
/// once per job: a job shared by the seeds of a condition (the one base model under three
/// metacontroller seeds) is one sample, not three. A run whose job of a column's stage is not
/// finished contributes nothing to that column. Conditions whose runs read the very same jobs,
/// seed for seed, for every column are one row (the metacontroller an `rl.task` grid or a
/// raw-action group reuses is shown once), named by what they share (`merged_condition`).
pub fn aggregate(sweep: &Sweep, columns: &[Column]) -> Vec<Row> {
    let mut stages: Vec<&str> = columns.iter().map(|c| c.stage.as_str()).collect();
    stages.sort();
    stages.dedup();
    let views = sweep.runs();
    // Each condition's jobs of the columns' stages, seed by seed, in plan order.
    type Signature<'a> = BTreeSet<(Option<u64>, Vec<Option<&'a str>>)>;
    let mut conditions: Vec<(&str, &Labels, Signature)> = Vec::new();
    for view in &views {
        let jobs = stages
            .iter()
            .map(|st| sweep.plan.job_of(view.run, st).map(|j| j.id.as_str()))
            .collect();
        match conditions.iter_mut().find(|(c, ..)| *c == view.condition) {
            Some((.., signature)) => {
                signature.insert((view.seed, jobs));
            }
            None => conditions.push((&view.condition, &view.labels, [(view.seed, jobs)].into())),
        }
    }
    // The row of each condition: that of the first one with the same jobs, if it has any.
    let mut row_of: BTreeMap<&str, usize> = BTreeMap::new();
    let mut members: Vec<Vec<&Labels>> = Vec::new();
    for (i, (condition, labels, signature)) in conditions.iter().enumerate() {
        let has_jobs = signature
            .iter()
            .any(|(_, ids)| ids.iter().any(Option::is_some));
        let shared = conditions[..i]
            .iter()
            .find(|(.., other)| has_jobs && other == signature)
            .map(|(other, ..)| row_of[other]);
        let row = shared.unwrap_or_else(|| {
            members.push(Vec::new());
            members.len() - 1
        });
        members[row].push(labels);
        row_of.insert(condition, row);
    }
    // Per row: the seeds that gave a value, and per column each job's value once.
    struct Cells<'a> {
        seeds: Vec<u64>,
        samples: Vec<Vec<(&'a str, f64)>>,
    }
    let mut rows: Vec<Cells> = (0..members.len())
        .map(|_| Cells {
            seeds: Vec::new(),
            samples: vec![Vec::new(); columns.len()],
        })
        .collect();
    for view in &views {
        let row = &mut rows[row_of[view.condition.as_str()]];
        let mut any = false;
        for (samples, col) in row.samples.iter_mut().zip(columns) {
            let Some(id) = sweep
                .plan
                .job_of(view.run, &col.stage)
                .map(|j| j.id.as_str())
            else {
                continue;
            };
            let value = sweep.summaries.get(id).and_then(|s| number(s, &col.path));
            if let Some(v) = value
                && !samples.iter().any(|(seen, _)| *seen == id)
            {
                samples.push((id, v));
                any = true;
            }
        }
        if any {
            row.seeds.extend(view.seed);
        }
    }
    members
        .iter()
        .zip(rows)
        .map(|(labels, row)| Row {
            condition: merged_condition(labels, &views),
            seeds: row.seeds,
            cells: row
                .samples
                .iter()
                .map(|s| Stat::of(&s.iter().map(|&(_, v)| v).collect::<Vec<_>>()))
                .collect(),
        })
        .collect()
}

/// The name of the conditions shown as one row: each label key with the value they share
/// (`ablation="frozen"`), or the values they take (`ablation="frozen" or "raw"`), and none
/// where they take every value the sweep gives it (the row does not depend on it); `all` when
/// no key is left. For one condition this is its own name (`RunView::condition`).
fn merged_condition(members: &[&Labels], runs: &[RunView]) -> String {
    let mut keys: Vec<&str> = Vec::new();
    for labels in members {
        for (k, _) in labels.iter() {
            if !keys.contains(&k.as_str()) {
                keys.push(k);
            }
        }
    }
    let mut parts = Vec::new();
    for key in keys {
        let here = values_of(members.iter().copied(), key);
        let everywhere = values_of(runs.iter().map(|r| &r.labels), key);
        if here.len() == 1 {
            parts.push(format!("{key}={}", here[0]));
        } else if here.len() < everywhere.len() {
            let alternatives: Vec<String> = here.iter().map(|v| v.to_string()).collect();
            parts.push(format!("{key}={}", alternatives.join(" or ")));
        }
    }
    if parts.is_empty() {
        "all".into()
    } else {
        parts.join(", ")
    }
}

/// The distinct values `key` takes over `labels`, in order.
fn values_of<'a>(labels: impl Iterator<Item = &'a Labels>, key: &str) -> Vec<&'a Value> {
    let mut out: Vec<&Value> = Vec::new();
    for (_, v) in labels.flat_map(|l| l.iter().filter(|(k, _)| k == key)) {
        if !out.contains(&v) {
            out.push(v);
        }
    }
    out
}

/// The rows as a Markdown table; conditions with no finished value are left out.
pub fn markdown(rows: &[Row], columns: &[Column], spread: Spread) -> String {
    let mut out = String::from("| condition | seeds |");
    for c in columns {
        out += &format!(" {} |", c.header);
    }
    out += "\n|---|---|";
    out += &"---|".repeat(columns.len());
    out.push('\n');
    for row in rows.iter().filter(|r| r.cells.iter().any(Option::is_some)) {
        let seeds: Vec<String> = row.seeds.iter().map(u64::to_string).collect();
        out += &format!("| {} | {} |", row.condition, seeds.join(","));
        for cell in &row.cells {
            out += &format!(" {} |", cell.map_or("–".into(), |s| s.show(spread)));
        }
        out.push('\n');
    }
    out
}

/// The rows as CSV: `condition,seeds` then `H.n,H.median,H.q25,H.q75,H.mean,H.sd` per column.
pub fn csv(rows: &[Row], columns: &[Column]) -> String {
    let mut out = String::from("condition,seeds");
    for c in columns {
        let h = format!("{}:{}", c.stage, c.path);
        for s in ["n", "median", "q25", "q75", "mean", "sd"] {
            out += &format!(",{h}.{s}");
        }
    }
    out.push('\n');
    for row in rows {
        let seeds: Vec<String> = row.seeds.iter().map(u64::to_string).collect();
        out += &format!(
            "\"{}\",{}",
            row.condition.replace('"', "\"\""),
            seeds.join(" ")
        );
        for cell in &row.cells {
            match cell {
                Some(s) => {
                    out += &format!(
                        ",{},{},{},{},{},{}",
                        s.n, s.median, s.q25, s.q75, s.mean, s.sd
                    )
                }
                None => out += ",,,,,,",
            }
        }
        out.push('\n');
    }
    out
}
