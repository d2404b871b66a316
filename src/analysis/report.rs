//! `tempo report results/NAME`: the store's REPORT.md with its tables (Markdown, and CSV
//! beside it), its SVG figures and the claims table (docs/analysis.md, "The report").
//!
//! A report is derived output and is rewritten on every call, but only over a REPORT.md that
//! tempo wrote (it starts with [`MARKER`]): a hand-written one is never replaced.

use super::claims::{self, Check, MetaRun, RlRun};
use super::frontier;
use super::plot::{self, Band, RdFamily, RdPoint, Trace};
use super::runs::{Family, RlKind, Sweep};
use super::table::{self, Column, Spread, Stat, fmt};
use crate::fsio::write_atomic;
use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// A frontier group with its fit, as [`claims::frontiers`] returns them.
type Fit = (
    claims::FrontierGroup,
    Result<frontier::Frontier, frontier::FrontierError>,
);

/// The first line of every REPORT.md tempo writes.
pub const MARKER: &str = "<!-- written by `tempo report`; rerun it to refresh -->";

/// The store's invocation log: one JSON line per `tempo run` / `tempo submit` on it.
pub const RUNS_LOG: &str = "runs.jsonl";

/// What [`write`] produced.
pub struct Written {
    pub path: PathBuf,
    pub checks: Vec<Check>,
    /// Figures that could not be drawn, with the reason (the report says so too).
    pub skipped: Vec<String>,
}

/// The headline columns of the metacontroller table (App. C.4 metrics, docs/analysis.md).
fn meta_columns() -> Vec<Column> {
    [
        ("distortion (nats/step)", "metrics.distortion"),
        ("rate (nats/step)", "metrics.rate"),
        ("rate (nats/traj.)", "metrics.rate_per_trajectory"),
        ("switches/traj.", "metrics.switches_per_trajectory"),
        ("β ∈ [0.1, 0.9]", "metrics.beta_ambiguous"),
        ("precision", "metrics.precision"),
        ("recall", "metrics.recall"),
        ("F1", "metrics.f1"),
    ]
    .iter()
    .map(|(h, p)| Column::new(h, "meta", p))
    .collect()
}

/// The headline columns of the CompILE table: the metacontroller's, each KL, the
/// reconstruction accuracy and the causal switch's F1 (docs/paper.md, "CompILE").
fn compile_columns() -> Vec<Column> {
    [
        ("distortion (nats/step)", "metrics.distortion"),
        ("rate (nats/step)", "metrics.rate"),
        ("KL_z (nats/step)", "metrics.rate_z"),
        ("KL_b (nats/step)", "metrics.rate_b"),
        ("switches/traj.", "metrics.switches_per_trajectory"),
        ("F1", "metrics.f1"),
        ("reconstruction acc.", "metrics.reconstruction_accuracy"),
        ("causal switch F1", "metrics.causal_f1"),
    ]
    .iter()
    .map(|(h, p)| Column::new(h, "compile", p))
    .collect()
}

/// The headline columns of the RL table.
fn rl_columns() -> Vec<Column> {
    [
        ("success at start", "curve.initial"),
        ("at 10⁴ episodes", "curve.at_1e4"),
        ("final (training)", "curve.last"),
        ("greedy eval", "greedy.stats.success_rate"),
        ("sampled eval", "sampled.stats.success_rate"),
        ("episodes", "episodes"),
    ]
    .iter()
    .map(|(h, p)| Column::new(h, "rl", p))
    .collect()
}

/// Writes `root/REPORT.md`, `root/tables/*.csv` and `root/figures/*.svg`.
pub fn write(sweep: &Sweep, spread: Spread) -> Result<Written> {
    let path = sweep.root.join("REPORT.md");
    if let Ok(old) = std::fs::read_to_string(&path)
        && !old.starts_with(MARKER)
    {
        bail!(
            "{} was not written by `tempo report`; move it away to write the report here",
            path.display()
        );
    }
    let checks = claims::check(sweep);
    let mut md = format!("{MARKER}\n# {}: report\n\n", sweep.plan.name);
    md += &provenance(sweep);
    md += "\n## Claims\n\n";
    md += "`tempo claims` checks these (thresholds and their reasons: `src/analysis/claims.rs`, \
           docs/analysis.md).\n\n";
    md += &claims::markdown(&checks);

    let figures = sweep.root.join("figures");
    let tables = sweep.root.join("tables");
    for dir in [&figures, &tables] {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut skipped = Vec::new();
    let mut figure = |md: &mut String, name: &str, caption: &str, svg: plot::PlotResult| match svg {
        Ok(svg) => match write_atomic(&figures.join(format!("{name}.svg")), svg.as_bytes()) {
            Ok(()) => *md += &format!("\n![{caption}](figures/{name}.svg)\n\n*{caption}*\n"),
            Err(e) => skipped.push(format!("{name}: {e}")),
        },
        Err(e) => {
            *md += &format!("\n*{caption}: not drawn ({e}).*\n");
            skipped.push(format!("{name}: {e}"));
        }
    };

    if let Some((layers, chance, depth)) = claims::probe_layers(sweep) {
        md += "\n## Probes (Fig. 3)\n\nHeld-out accuracy of a linear probe of the subgoal per \
               layer (0 = the embedding), over probe jobs.\n\n| layer | accuracy |\n|---|---|\n";
        for (l, s) in &layers {
            let _ = writeln!(md, "| {l} | {} |", s.show(spread));
        }
        let _ = writeln!(
            md,
            "\nchance {} (the larger of 1/subgoals and the majority guess), depth L = {depth}",
            fmt(chance)
        );
        let band = band_of("probe", layers.iter().map(|(l, s)| (*l as f64, *s)));
        figure(
            &mut md,
            "probe-layers",
            "Probe accuracy by layer, median and IQR over probe jobs, with chance",
            plot::bands(
                "Subgoal probe accuracy by layer (Fig. 3)",
                "layer (0 = embedding)",
                "held-out accuracy",
                &[band],
                false,
                Some((0.0, 1.0)),
                Some(("chance", chance)),
            ),
        );
    }

    let controls = claims::control_conditions(sweep);
    let several = controls.len() > 1;
    if !controls.is_empty() {
        md += "\n## Supervised controllers (Fig. 4)\n\nPer controlled layer: the fraction of \
               episodes of the controllers' task that complete its first unseen transition, and \
               the task's full success";
        md += if several {
            ", per condition of the sweep (its labels but the seed).\n"
        } else {
            ".\n"
        };
    }
    for (condition, c) in &controls {
        if several {
            let _ = writeln!(md, "\n### {condition}");
        }
        let layers: std::collections::BTreeSet<usize> =
            c.rate.keys().chain(c.success.keys()).copied().collect();
        let cell = |m: &BTreeMap<usize, Stat>, l| m.get(l).map_or("–".into(), |s| s.show(spread));
        match &c.transition {
            Some(t) => {
                let _ = write!(md, "\n| layer | takes {t} | success |\n|---|---|---|\n");
                for l in &layers {
                    let _ = writeln!(
                        md,
                        "| {l} | {} | {} |",
                        cell(&c.rate, l),
                        cell(&c.success, l)
                    );
                }
            }
            None => {
                md += "\nThe task has no transition that pretraining never shows.\n\n\
                       | layer | success |\n|---|---|\n";
                for l in &layers {
                    let _ = writeln!(md, "| {l} | {} |", cell(&c.success, l));
                }
            }
        }
        if let (Some(t), Some(u)) = (&c.transition, &c.uncontrolled) {
            let _ = writeln!(md, "\nuncontrolled base: {} take {t}", u.show(spread));
        }
        chain_table(&mut md, c, spread);
        let mut series = vec![band_of(
            "task success",
            c.success.iter().map(|(l, s)| (*l as f64, *s)),
        )];
        if let Some(t) = &c.transition {
            series.insert(
                0,
                band_of(
                    &format!("takes {t}"),
                    c.rate.iter().map(|(l, s)| (*l as f64, *s)),
                ),
            );
        }
        let (name, title) = if several {
            (
                format!("control-layers-{}", slug(condition)),
                format!("Supervised controllers by layer, {condition}"),
            )
        } else {
            (
                "control-layers".into(),
                "Supervised controllers by layer (Fig. 4)".into(),
            )
        };
        figure(
            &mut md,
            &name,
            "Controllers by layer: first unseen transition and success on the task, with the \
             uncontrolled base's transition rate",
            plot::bands(
                &title,
                "controlled layer",
                "fraction of episodes",
                &series,
                false,
                Some((0.0, 1.0)),
                c.uncontrolled.as_ref().map(|u| ("uncontrolled", u.median)),
            ),
        );
    }

    let metas = claims::meta_runs(sweep);
    if !metas.is_empty() {
        md += "\n## Metacontroller (Figs. 6, 7, A3)\n\nPer condition, over seeds ";
        md += spread_text(spread);
        md += "; metrics on held-out D* trajectories; switches count β > 0.5 including the \
               first step; boundaries match within ±2 steps.\n\n";
        for (stage, cols, title) in [
            ("meta", meta_columns(), ""),
            (
                "compile",
                compile_columns(),
                "CompILE (App. C.4.3), measured the same way:\n\n",
            ),
        ] {
            if sweep.finished(stage).is_empty() {
                continue;
            }
            md += title;
            let rows = table::aggregate(sweep, &cols);
            md += &table::markdown(&rows, &cols, spread);
            md += "\n";
            write_atomic(
                &tables.join(format!("{stage}.csv")),
                table::csv(&rows, &cols).as_bytes(),
            )?;
        }
        let fits = claims::frontiers(&metas);
        md += &frontier_section(&metas, &fits);
        figure(
            &mut md,
            "rate-distortion",
            "Rate–distortion plane: every metacontroller run, the fitted lower frontier per \
             family, subgoal-aligned runs starred",
            plot::rate_distortion(
                "Rate–distortion (Fig. 7)",
                "distortion: action NLL (nats/step)",
                "rate: KL (nats/step)",
                &rd_families(&metas, &fits),
                true,
            ),
        );
        if let Some(traces) = beta_traces(sweep, &metas) {
            figure(
                &mut md,
                "beta-traces",
                &traces.0,
                plot::beta_traces("β under the true subgoal changes (Fig. 6)", &traces.1),
            );
        }
    }

    let rls = claims::rl_runs(sweep);
    if !rls.is_empty() {
        md += "\n## RL on the post-training task (Fig. 8, A5)\n\nPer condition, over RL seeds ";
        md += spread_text(spread);
        md += ".\n\n";
        let cols = rl_columns();
        let rows = table::aggregate(sweep, &cols);
        md += &table::markdown(&rows, &cols, spread);
        write_atomic(&tables.join("rl.csv"), table::csv(&rows, &cols).as_bytes())?;
        let mut tasks: Vec<&str> = rls.iter().map(|r| r.task.as_str()).collect();
        tasks.sort();
        tasks.dedup();
        for task in tasks {
            let name = format!("rl-success-{}", slug(task));
            figure(
                &mut md,
                &name,
                &format!(
                    "Training success against episodes on task `{task}`, median and IQR over \
                     RL seeds"
                ),
                plot::bands(
                    &format!("RL success, task {task} (Fig. 8)"),
                    "episodes",
                    "success rate",
                    &rl_bands(&rls, task),
                    true,
                    Some((0.0, 1.0)),
                    None,
                ),
            );
        }
    }

    let probe = claims::probe_layers(sweep);
    if let Some(rows) = layer_rows(&metas, &rls, probe.as_ref().map(|p| &p.0)) {
        let cols = layer_columns();
        md += "\n## By controlled layer (Figs. 3–4, Tables A9–A10)\n\nThe frozen-base \
               metacontroller at each controlled layer (0 = the embedding, L = the last \
               block's output), per α, over seeds ";
        md += spread_text(spread);
        md += "; internal RL's final training success on the post-training task on each; the \
               subgoals per episode of its code search's best constant code (per layout, the \
               most subgoals one code z ~ N(0, I) held for the whole episode completes: how far \
               the codes alone steer the base, graded where every success is 0); the probe's \
               held-out accuracy at that layer (every α's row repeats it).\n\n";
        let table: Vec<table::Row> = rows.iter().map(|r| r.row.clone()).collect();
        md += &table::markdown(&table, &cols, spread).replace("| condition |", "| α, layer |");
        md += &layer_reading(&rows);
        write_atomic(
            &tables.join("layers.csv"),
            table::csv(&table, &cols).as_bytes(),
        )?;
        figure(
            &mut md,
            "layers",
            "By controlled layer: boundary F1, rate, distortion, internal-RL success and the \
             best constant code's subgoals per episode per α (median and IQR over seeds), and \
             the probe's accuracy with chance",
            plot::panels(
                "Metacontroller by controlled layer",
                "controlled layer (0 = embedding)",
                &layer_panels(&rows, probe.as_ref()),
            ),
        );
    }

    let all = Column::every(sweep);
    let rows = table::aggregate(sweep, &all);
    write_atomic(&tables.join("all.csv"), table::csv(&rows, &all).as_bytes())?;
    md += "\n## Files\n\n`tables/all.csv`: every numeric metric of the index per condition \
           (n, median, quartiles, mean, sd); `tables/meta.csv`, `tables/rl.csv`: the tables \
           above; `index.csv`: one row per run.\n";
    write_atomic(&path, md.as_bytes())?;
    Ok(Written {
        path,
        checks,
        skipped,
    })
}

/// The by-layer table's columns, in [`layer_columns`]' order.
const F1: usize = 0;
const RATE: usize = 2;
const DISTORTION: usize = 3;
const RL_SUCCESS: usize = 4;
const BEST_CODE: usize = 5;

/// The by-layer table's columns; [`layer_rows`] fills them in this order.
fn layer_columns() -> Vec<Column> {
    [
        ("F1", "meta", "metrics.f1"),
        ("switches/traj.", "meta", "metrics.switches_per_trajectory"),
        ("rate (nats/step)", "meta", "metrics.rate"),
        ("distortion (nats/step)", "meta", "metrics.distortion"),
        ("internal RL success", "rl", "curve.last"),
        (
            "best code: subgoals/episode",
            "rl",
            "code_search.best_subgoals",
        ),
        ("probe accuracy", "probe", "layers[layer].val_acc"),
    ]
    .iter()
    .map(|(h, stage, p)| Column::new(h, stage, p))
    .collect()
}

/// One row of the by-layer table: the base's depth L, its series (the α, and L where the
/// sweep varies the depth: one line per series in the figure), its controlled layer and the
/// table row.
struct LayerRow {
    depth: usize,
    series: String,
    layer: usize,
    row: table::Row,
}

/// Per (L, α, controlled layer) of the frozen-base runs, ascending: the [`layer_columns`]
/// statistics over seeds. None unless those runs control more than one layer.
fn layer_rows(
    metas: &[MetaRun],
    rls: &[RlRun],
    probe: Option<&BTreeMap<usize, Stat>>,
) -> Option<Vec<LayerRow>> {
    let frozen: Vec<&MetaRun> = metas
        .iter()
        .filter(|r| r.family == Family::Frozen)
        .collect();
    if !claims::varies(frozen.iter().map(|r| r.layer)) {
        return None;
    }
    let depths = claims::varies(frozen.iter().map(|r| r.depth));
    let mut keys: Vec<(usize, f64, usize)> =
        frozen.iter().map(|r| (r.depth, r.alpha, r.layer)).collect();
    keys.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
    keys.dedup();
    let rows = keys
        .into_iter()
        .map(|(depth, alpha, layer)| {
            let runs: Vec<&MetaRun> = frozen
                .iter()
                .filter(|r| (r.depth, r.alpha, r.layer) == (depth, alpha, layer))
                .copied()
                .collect();
            let stat =
                |f: fn(&MetaRun) -> f64| Stat::of(&runs.iter().map(|r| f(r)).collect::<Vec<_>>());
            let rl: Vec<&RlRun> = rls
                .iter()
                .filter(|r| r.kind == RlKind::Internal(Family::Frozen) && r.task == "post")
                .filter(|r| r.depth == depth && r.steering == Some((layer, alpha)))
                .collect();
            let best_code: Vec<f64> = rl.iter().filter_map(|r| r.best_code_subgoals).collect();
            let mut seeds: Vec<u64> = runs.iter().map(|r| r.seed).collect();
            seeds.sort();
            let series = match depths {
                true => format!("L = {depth}, α = {alpha}"),
                false => format!("α = {alpha}"),
            };
            LayerRow {
                depth,
                layer,
                row: table::Row {
                    condition: format!("{series}, layer {layer}"),
                    seeds,
                    cells: vec![
                        stat(|r| r.f1),
                        stat(|r| r.switches),
                        stat(|r| r.rate),
                        stat(|r| r.distortion),
                        Stat::of(&rl.iter().map(|r| r.last).collect::<Vec<_>>()),
                        Stat::of(&best_code),
                        // One probe job per sweep: its depth is the runs' when it does not vary.
                        probe
                            .filter(|_| !depths)
                            .and_then(|p| p.get(&layer).copied()),
                    ],
                },
                series,
            }
        })
        .collect();
    Some(rows)
}

/// The series of `rows`, in row order.
fn layer_series(rows: &[LayerRow]) -> Vec<&str> {
    let mut out: Vec<&str> = Vec::new();
    for r in rows {
        if !out.contains(&r.series.as_str()) {
            out.push(&r.series);
        }
    }
    out
}

/// Which layer is best per series by median F1, by median internal-RL success (the paper
/// reads mid-depth as best for both) and by the best constant code's subgoals per episode (the
/// graded reading where every success is 0), one sentence per measure; ties list every best
/// layer.
fn layer_reading(rows: &[LayerRow]) -> String {
    let mut md = String::new();
    for (col, what) in [
        (F1, "boundary F1"),
        (RL_SUCCESS, "internal-RL success"),
        (BEST_CODE, "subgoals per episode of the best constant code"),
    ] {
        let parts: Vec<String> = layer_series(rows)
            .into_iter()
            .filter_map(|name| {
                let v: Vec<(usize, f64)> = rows
                    .iter()
                    .filter(|r| r.series == name)
                    .filter_map(|r| Some((r.layer, r.row.cells[col]?.median)))
                    .collect();
                let best = v.iter().map(|x| x.1).reduce(f64::max)?;
                let at: Vec<String> = v
                    .iter()
                    .filter(|x| x.1 == best)
                    .map(|x| x.0.to_string())
                    .collect();
                Some(format!("{name}: layer {} ({})", at.join(", "), fmt(best)))
            })
            .collect();
        if !parts.is_empty() {
            let _ = writeln!(md, "\nBest by median {what}: {}.", parts.join("; "));
        }
    }
    md
}

/// The by-layer figure's panels: one per metric with one series per α (and L), then the probe's
/// accuracy by layer with chance; a panel without data is left out.
fn layer_panels(
    rows: &[LayerRow],
    probe: Option<&(BTreeMap<usize, Stat>, f64, usize)>,
) -> Vec<plot::Panel> {
    let depths = claims::varies(rows.iter().map(|r| r.depth));
    let series = |col: usize| -> Vec<Band> {
        layer_series(rows)
            .into_iter()
            .map(|name| {
                let points = rows
                    .iter()
                    .filter(|r| r.series == name)
                    .filter_map(|r| Some((r.layer as f64, r.row.cells[col]?)));
                band_of(name, points)
            })
            .filter(|b| !b.x.is_empty())
            .collect()
    };
    let panel = |title: &str, y_label: &str, y_range, series: Vec<Band>, reference| plot::Panel {
        title: title.into(),
        y_label: y_label.into(),
        series,
        y_range,
        reference,
    };
    let unit = Some((0.0, 1.0));
    let (probe, chance) = match probe.filter(|_| !depths) {
        Some((layers, chance, _)) => (
            vec![band_of(
                "probe",
                layers.iter().map(|(l, s)| (*l as f64, *s)),
            )],
            Some(("chance".to_string(), *chance)),
        ),
        None => (vec![], None),
    };
    [
        panel("boundary F1 of β", "F1", unit, series(F1), None),
        panel("rate: KL", "nats/step", None, series(RATE), None),
        panel(
            "distortion: action NLL",
            "nats/step",
            None,
            series(DISTORTION),
            None,
        ),
        panel(
            "internal RL: final success on the post-training task",
            "success rate",
            unit,
            series(RL_SUCCESS),
            None,
        ),
        panel(
            "code search: subgoals per episode of the best constant code",
            "subgoals",
            None,
            series(BEST_CODE),
            None,
        ),
        panel("subgoal probe", "held-out accuracy", unit, probe, chance),
    ]
    .into_iter()
    .filter(|p| !p.series.is_empty())
    .collect()
}

fn spread_text(spread: Spread) -> &'static str {
    match spread {
        Spread::Iqr => "(median [25th, 75th percentile])",
        Spread::Sd => "(mean ± population sd)",
    }
}

/// Where the controlled episodes break off: per position of the controllers' task, the fraction
/// of the episodes able to start that subgoal that started it (docs/analysis.md, "Where
/// controlled episodes break off"). Nothing for summaries written before the chain counts.
fn chain_table(md: &mut String, c: &claims::ControlLayers, spread: Spread) {
    if c.chain.is_empty() {
        return;
    }
    let heads: Vec<String> = c
        .subgoals
        .iter()
        .enumerate()
        .map(|(k, g)| match k {
            0 => format!("{g} first"),
            _ => format!("{}->{g}", c.subgoals[k - 1]),
        })
        .collect();
    let _ = write!(
        md,
        "\nWhere the episodes break off: for each subgoal of the task in order, the fraction of \
         the episodes that could start it (all of them for the first; then those that completed \
         the one before) that did. A row's product, times the share of started subgoals that \
         were completed, is its success.\n\n| controlled layer | {} |\n|---|{}\n",
        heads.join(" | "),
        "---|".repeat(heads.len())
    );
    let row = |md: &mut String, name: &str, stats: &[Option<Stat>]| {
        let cells: Vec<String> = stats
            .iter()
            .map(|s| s.as_ref().map_or("–".into(), |s| s.show(spread)))
            .collect();
        let _ = writeln!(md, "| {name} | {} |", cells.join(" | "));
    };
    if !c.uncontrolled_chain.is_empty() {
        row(md, "none", &c.uncontrolled_chain);
    }
    for (l, stats) in &c.chain {
        row(md, &l.to_string(), stats);
    }
}

/// A file-name part of `text`: its alphanumeric runs joined by `-` (`ablation="a b"` →
/// `ablation-a-b`).
fn slug(text: &str) -> String {
    text.split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .collect::<Vec<_>>()
        .join("-")
}

/// A by-layer (or by-x) series from per-x statistics.
fn band_of(name: &str, points: impl Iterator<Item = (f64, Stat)>) -> Band {
    let mut b = Band {
        name: name.into(),
        x: vec![],
        median: vec![],
        lo: vec![],
        hi: vec![],
    };
    for (x, s) in points {
        b.x.push(x);
        b.median.push(s.median);
        b.lo.push(s.q25);
        b.hi.push(s.q75);
    }
    b
}

/// Per RL kind on `task`: success against episodes, median and IQR over seeds at the episode
/// counts every seed logged.
fn rl_bands(rls: &[RlRun], task: &str) -> Vec<Band> {
    let mut kinds: BTreeMap<RlKind, Vec<&RlRun>> = BTreeMap::new();
    for r in rls.iter().filter(|r| r.task == task) {
        kinds.entry(r.kind).or_default().push(r);
    }
    kinds
        .into_iter()
        .map(|(kind, runs)| {
            let xs: Vec<f64> = runs[0]
                .curve
                .iter()
                .map(|p| p.0)
                .filter(|x| runs.iter().all(|r| r.curve.iter().any(|p| p.0 == *x)))
                .collect();
            let points = xs.iter().map(|x| {
                let at: Vec<f64> = runs
                    .iter()
                    .map(|r| r.curve.iter().find(|p| p.0 == *x).expect("filtered").1)
                    .collect();
                (*x, Stat::of(&at).expect("one run at least"))
            });
            band_of(&format!("{} (n = {})", kind.name(), runs.len()), points)
        })
        .collect()
}

/// The frontier per family: its knots with the slope on each side, the largest slope
/// discontinuity, and the tangent check of every α (docs/frontier.md).
fn frontier_section(metas: &[MetaRun], fits: &[Fit]) -> String {
    let mut md = String::from(
        "\n### Rate–distortion frontier\n\nPer family, the lower frontier of the (distortion, \
         rate) points of every run (nats/step), fitted as a non-increasing convex \
         piecewise-linear function by a linear program solved with clarabel (docs/frontier.md). \
         A run is subgoal-aligned when its boundary F1 ≥ ",
    );
    md += &format!(
        "{}. Minimising distortion + α·rate puts the run for α where the frontier's slope is \
         −1/α: the last table gives, per α, the α range the frontier's slopes at each run's \
         distortion imply and how far α lies outside it (decades, median over seeds).\n",
        claims::thresholds::ALIGNED_F1
    );
    for (group, fit) in fits {
        let _ = write!(md, "\n**{}**: ", group.name());
        let f = match fit {
            Ok(f) => f,
            Err(e) => {
                let _ = writeln!(md, "no frontier ({e}).");
                continue;
            }
        };
        md += "knots (distortion, rate, slope left → right): ";
        let knots: Vec<String> = (0..f.knots.len())
            .map(|i| {
                let (l, r) = f.slopes_at(i);
                format!(
                    "({}, {}, {} → {})",
                    fmt(f.knots[i].0),
                    fmt(f.knots[i].1),
                    fmt(l),
                    fmt(r)
                )
            })
            .collect();
        md += &knots.join("; ");
        match f.largest_kink() {
            Some(k) => {
                let _ = writeln!(
                    md,
                    ". Largest slope discontinuity {} (from {} to {}) at distortion {}.",
                    fmt(k.jump),
                    fmt(k.left),
                    fmt(k.right),
                    fmt(k.x)
                );
            }
            None => md += ". Fewer than 3 knots: no interior discontinuity.\n",
        }
        md += "\n| α | runs | aligned | implied α range (median run) | inside | deviation (decades) |\n|---|---|---|---|---|---|\n";
        for (alpha, runs) in claims::alphas(metas.iter().filter(|r| group.contains(r))) {
            let tangents: Vec<frontier::Tangent> = runs
                .iter()
                .map(|r| f.tangent(r.distortion, alpha))
                .collect();
            let inside = tangents.iter().filter(|t| t.inside).count();
            // The median by order (deviations may be +∞: α = 0 off the leftmost knot).
            let mut devs: Vec<f64> = tangents.iter().map(|t| t.log10_deviation).collect();
            devs.sort_by(f64::total_cmp);
            let dev = devs[devs.len() / 2];
            let mut mid: Vec<&frontier::Tangent> = tangents.iter().collect();
            mid.sort_by(|a, b| a.x.total_cmp(&b.x));
            let m = mid[mid.len() / 2];
            let aligned = runs.iter().filter(|r| r.aligned()).count();
            let _ = writeln!(
                md,
                "| {alpha} | {} | {aligned} | [{}, {}] | {inside}/{} | {} |",
                runs.len(),
                fmt(m.alpha_lo),
                fmt(m.alpha_hi),
                runs.len(),
                fmt(dev)
            );
        }
    }
    md
}

/// The rate–distortion figure's families: every run's point, starred when aligned, labelled by
/// α once per α (the first seed), with the family's frontier.
fn rd_families(metas: &[MetaRun], fits: &[Fit]) -> Vec<RdFamily> {
    fits.iter()
        .map(|(group, fit)| {
            let mut labelled: Vec<f64> = Vec::new();
            let points = metas
                .iter()
                .filter(|r| group.contains(r))
                .map(|r| {
                    let label = (!labelled.contains(&r.alpha)).then(|| {
                        labelled.push(r.alpha);
                        format!("α={}", r.alpha)
                    });
                    RdPoint {
                        x: r.distortion,
                        y: r.rate,
                        aligned: r.aligned(),
                        label,
                    }
                })
                .collect();
            RdFamily {
                name: group.name(),
                points,
                frontier: fit.as_ref().map(|f| f.knots.clone()).unwrap_or_default(),
            }
        })
        .collect()
}

/// How many held-out trajectories the β figure shows.
const TRACES_SHOWN: usize = 4;

/// β traces of the frozen, learned-switch run with the best F1 of those whose traces.mcap is in
/// the store, with the caption naming the run.
fn beta_traces(sweep: &Sweep, metas: &[MetaRun]) -> Option<(String, Vec<Trace>)> {
    // A record from git has no traces.mcap unless a run restored it. Of equal F1, the last.
    let mut frozen: Vec<&MetaRun> = metas
        .iter()
        .rev()
        .filter(|r| r.family == Family::Frozen)
        .collect();
    frozen.sort_by(|a, b| b.f1.total_cmp(&a.f1));
    let (run, traces) = frozen.into_iter().find_map(|run| {
        let file = sweep.job_dir(&run.id).join("traces.mcap");
        let traces = crate::stages::meta::traces::read_traces(&file).ok()??;
        Some((run, traces))
    })?;
    let shown: Vec<Trace> = traces
        .iter()
        .take(TRACES_SHOWN)
        .map(|t| Trace {
            title: format!("trajectory {}", t.index),
            beta: t.beta.iter().map(|&b| b as f64).collect(),
            boundaries: (1..t.switches.len()).filter(|&s| t.switches[s]).collect(),
            threshold: 0.5,
        })
        .collect();
    if shown.is_empty() {
        return None;
    }
    Some((
        format!(
            "β of the frozen-base metacontroller α = {}{}, seed {} (F1 {}) on held-out \
             trajectories; dashed: the true subgoal changes",
            run.alpha,
            if metas.iter().any(|r| r.layer != run.layer) {
                format!(" at layer {}", run.layer)
            } else {
                String::new()
            },
            run.seed,
            fmt(run.f1)
        ),
        shown,
    ))
}

/// The provenance: what produced the store (its invocation log), and how far it got.
fn provenance(sweep: &Sweep) -> String {
    let mut md = String::from("Store `");
    md += &sweep.root.display().to_string();
    md += "`, sweep file `sweep.toml` beside this report.\n\n";
    let log = read_runs_log(&sweep.root);
    if log.is_empty() {
        md += "No invocation log (`runs.jsonl`): the store was made before tempo recorded one.\n";
    } else {
        md += "| command | commit | started (UTC) | wall | ran | restored | reused | failed |\n\
               |---|---|---|---|---|---|---|---|\n";
        let mut total = 0.0;
        for r in &log {
            let s = r["seconds"].as_f64().unwrap_or(0.0);
            total += s;
            let _ = writeln!(
                md,
                "| `{}` | {} | {} | {:.0} s | {} | {} | {} | {} |",
                r["command"].as_str().unwrap_or("?"),
                r["commit"].as_str().unwrap_or("?"),
                r["started"].as_str().unwrap_or("?"),
                s,
                r["ran"],
                // Logs written before records could be restored restored nothing.
                r["restored"].as_u64().unwrap_or(0),
                // Logs written before `--reuse` existed reused nothing.
                r["reused"].as_u64().unwrap_or(0),
                r["failed"]
            );
        }
        let _ = writeln!(
            md,
            "\nWall time over these invocations: {:.1} min.",
            total / 60.0
        );
    }
    md += "\n| stage | jobs done / planned |\n|---|---|\n";
    for (stage, done, planned) in sweep.progress() {
        let _ = writeln!(md, "| {stage} | {done} / {planned} |");
    }
    md
}

fn read_runs_log(root: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(root.join(RUNS_LOG))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// One `tempo run`/`tempo submit` invocation, as [`record_invocation`] logs it.
pub struct Invocation {
    pub started: std::time::SystemTime,
    /// The commit of the working directory when it started ([`commit`]).
    pub commit: String,
    pub seconds: f64,
    pub ran: usize,
    /// Committed records run again to restore their outputs (docs/architecture.md,
    /// "Committing a store").
    pub restored: usize,
    pub failed: usize,
    /// Jobs copied in from other stores (`--reuse`) rather than run.
    pub reused: usize,
}

/// Appends an invocation to the store's `runs.jsonl` (appended, never rewritten): the command
/// line, the commit of the working directory when it started (a `-dirty` suffix for
/// uncommitted changes), when it started and how long it took.
pub fn record_invocation(root: &Path, inv: &Invocation) -> Result<()> {
    use std::io::Write as _;
    let command = std::env::args()
        .enumerate()
        .map(|(i, a)| if i == 0 { "tempo".into() } else { a })
        .collect::<Vec<_>>()
        .join(" ");
    let line = serde_json::json!({
        "command": command,
        "commit": inv.commit,
        "started": utc(inv.started),
        "seconds": inv.seconds,
        "ran": inv.ran,
        "restored": inv.restored,
        "failed": inv.failed,
        "reused": inv.reused,
    });
    let path = root.join(RUNS_LOG);
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    writeln!(f, "{line}").with_context(|| format!("cannot append to {}", path.display()))
}

/// `git describe --always --dirty` of the working directory ("unknown" outside a checkout): taken
/// when a run starts, so edits made while it runs do not change what it records.
pub fn commit() -> String {
    std::process::Command::new("git")
        .args(["describe", "--always", "--dirty", "--abbrev=7"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

/// `YYYY-MM-DD HH:MM:SS` in UTC (civil-from-days, Howard Hinnant's algorithm).
fn utc(t: std::time::SystemTime) -> String {
    let secs = t
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}
