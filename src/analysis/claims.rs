//! The paper's claims C1–C6 as checks over a sweep store (docs/analysis.md, "Claims"): each
//! names the paper's figure, measures the store's figure with its spread over seeds, compares it
//! with a threshold and says PASS, FAIL or NOT MEASURED (the store lacks the stage or the
//! condition the check needs). `tempo claims` prints them and fails on any FAIL.
//!
//! A claim the paper states in several parts (C3: aligned, sparse, quasi-binary) is checked part
//! by part, so a partial reproduction shows which part holds.

use super::frontier::{self, Frontier};
use super::runs::{Family, JobView, RlKind, Sweep, number};
use super::table::{Spread, Stat, fmt};
use crate::env::tasks::transitions;
use std::collections::BTreeMap;

/// Every threshold of the claim checks, in one place.
pub mod thresholds {
    /// C1: a probe is "decodable" this far above chance (1 / subgoals). The paper's probes go
    /// from ≈30% to ≈50% over four subgoal classes, i.e. up to 0.25 above chance; 0.1 is well
    /// above a probe's seed-to-seed spread (±0.02 at the cpu preset).
    pub const PROBE_ABOVE_CHANCE: f64 = 0.1;
    /// C1: "best from mid-depth on": the best layer at or past L/2 beats the embedding by this.
    pub const PROBE_PAST_EMBEDDING: f64 = 0.05;
    /// C2: a controller steers through an unseen transition when it completes the post task's
    /// first unseen transition in at least this fraction of episodes (the paper's Fig. 4 shows
    /// full post-training successes of 0.2–0.6; the first transition is a necessary part of it)…
    pub const STEER_MIN_RATE: f64 = 0.05;
    /// … and at least this many times as often as the uncontrolled base model.
    pub const STEER_FACTOR: f64 = 5.0;
    /// C3/C5: a run's switching is subgoal-aligned when its boundary F1 (β > 0.5 against the
    /// true subgoal changes, ±2 steps) reaches this. The paper labels runs by eye (Fig. 7's ★);
    /// at the cpu preset aligned runs have F1 ≥ 0.99 and the nearest unaligned ones ≤ 0.95.
    pub const ALIGNED_F1: f64 = 0.9;
    /// C3: sparse = at most this many switches per trajectory beyond the true changes plus the
    /// first step (β_1 ≡ 1).
    pub const SPARSE_EXTRA_SWITCHES: f64 = 1.0;
    /// C3: quasi-binary = at most this fraction of β values in [0.1, 0.9] (Fig. 6/A3 show β
    /// near 0 or 1 almost everywhere).
    pub const QUASI_BINARY_AMBIGUOUS: f64 = 0.1;
    /// C4: internal RL "solves" the post-training task at this final success (training success
    /// of the last iteration, median over seeds): a majority of episodes.
    pub const RL_SOLVED: f64 = 0.5;
    /// C4: a baseline "fails" at or below this final success. The paper's baselines stay near
    /// zero within 10⁶ episodes.
    pub const RL_FAILED: f64 = 0.05;
    /// C5: co-training "collapses" where a run makes at most this many switches per trajectory
    /// (one switch at the start, plus rounding over trajectories)…
    pub const COLLAPSED_SWITCHES: f64 = 1.2;
    /// … and the claim's "for most α" means more than this fraction of the α > 0 swept.
    pub const COLLAPSED_MOST: f64 = 0.5;
    /// C6: forced switching "starts above chance": any success in the first iteration. Chance
    /// for the sparse post-training task is about 10⁻⁶ per episode (the paper's random play),
    /// so one success in a few hundred episodes is far above it.
    pub const FORCED_START: f64 = 0.0;
    /// C6: "does not improve": final minus initial success at most this.
    pub const FORCED_GAIN: f64 = 0.05;
}
use thresholds as t;

/// A check's outcome.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    Pass,
    Fail,
    /// The store lacks what the check needs (a stage, a condition, a layer).
    NotMeasured,
}

impl Verdict {
    fn of(pass: bool) -> Verdict {
        if pass { Verdict::Pass } else { Verdict::Fail }
    }

    /// As printed in the claims table.
    pub fn label(self) -> &'static str {
        match self {
            Verdict::Pass => "PASS",
            Verdict::Fail => "FAIL",
            Verdict::NotMeasured => "NOT MEASURED",
        }
    }
}

/// One row of the claims table.
#[derive(Clone, Debug)]
pub struct Check {
    /// `C1` … `C6`.
    pub id: &'static str,
    /// The part of the claim this row checks.
    pub claim: String,
    /// The paper's figure and number.
    pub paper: &'static str,
    /// The store's figure, with its spread over seeds; or why it is not measured.
    pub measured: String,
    /// What the measured figure must satisfy.
    pub threshold: String,
    pub verdict: Verdict,
}

impl Check {
    fn missing(id: &'static str, claim: &str, paper: &'static str, why: String) -> Check {
        Check {
            id,
            claim: claim.into(),
            paper,
            measured: why,
            threshold: "–".into(),
            verdict: Verdict::NotMeasured,
        }
    }
}

/// Every check, C1 to C6, on `sweep`.
pub fn check(sweep: &Sweep) -> Vec<Check> {
    let mut out = Vec::new();
    out.extend(c1(sweep));
    out.extend(c2(sweep));
    out.extend(c3(sweep));
    out.extend(c4(sweep));
    out.extend(c5(sweep));
    out.extend(c6(sweep));
    out
}

/// The claims table as Markdown.
pub fn markdown(checks: &[Check]) -> String {
    let mut s = String::from(
        "| id | claim | paper | measured | threshold | verdict |\n|---|---|---|---|---|---|\n",
    );
    for c in checks {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} |\n",
            c.id,
            c.claim,
            c.paper,
            c.measured,
            c.threshold,
            c.verdict.label()
        );
    }
    s
}

/// "not run": a stage absent from the plan; "not finished": planned, no job done yet.
fn absent(sweep: &Sweep, stage: &str) -> String {
    if sweep.plans(stage) {
        format!("no {stage} job has finished yet")
    } else {
        format!("the sweep has no {stage} stage")
    }
}

/// " (N finished STAGE jobs lack a metric …)" when some summaries could not be read, else "".
fn dropped(sweep: &Sweep, stage: &str, kept: usize) -> String {
    let n = sweep.finished(stage).len().saturating_sub(kept);
    if n == 0 {
        String::new()
    } else {
        format!(" ({n} finished {stage} jobs lack a metric: null or missing in summary.json)")
    }
}

fn stat_of(values: &[f64]) -> Stat {
    Stat::of(values).expect("callers pass at least one value")
}

/// Per-layer statistics over the jobs of a per-layer stage: layer → values over jobs.
fn by_layer<T>(
    jobs: &[(JobView, &serde_json::Value)],
    value: impl Fn(&JobView, &serde_json::Value) -> Option<T>,
) -> BTreeMap<usize, Vec<T>> {
    let mut out: BTreeMap<usize, Vec<T>> = BTreeMap::new();
    for (job, s) in jobs {
        for l in s["layers"].as_array().into_iter().flatten() {
            if let (Some(layer), Some(v)) = (l["layer"].as_u64(), value(job, l)) {
                out.entry(layer as usize).or_default().push(v);
            }
        }
    }
    out
}

/// The probes' held-out accuracy per layer (over probe jobs), the chance level and the depth L.
/// The probes' held-out accuracy per layer (over probe jobs), the level a probe must beat (the
/// larger of chance, 1/subgoals, and always guessing the most frequent held-out subgoal) and the
/// depth L; None without a finished probe job that has both.
pub fn probe_layers(sweep: &Sweep) -> Option<(BTreeMap<usize, Stat>, f64, usize)> {
    let jobs = sweep.finished("probe");
    let (job, first) = jobs.first()?;
    let chance = number(first, "chance")?.max(number(first, "majority").unwrap_or(0.0));
    let layers: BTreeMap<usize, Stat> = by_layer(&jobs, |_, l| number(l, "val_acc"))
        .into_iter()
        .map(|(l, v)| (l, stat_of(&v)))
        .collect();
    (!layers.is_empty()).then_some((layers, chance, job.config.base.layers))
}

fn c1(sweep: &Sweep) -> Vec<Check> {
    const PAPER: &str = "Fig. 3, A1: ≈0.3 → ≈0.5, best from layer 4 of 6";
    let claims = [
        "the subgoal is linearly decodable from the residual stream",
        "decoding is best from mid-depth on",
    ];
    let Some((layers, chance, depth)) = probe_layers(sweep) else {
        let why = if sweep.finished("probe").is_empty() {
            absent(sweep, "probe")
        } else {
            "no probe summary has `chance` and a layer's `val_acc`".into()
        };
        return claims
            .iter()
            .map(|c| Check::missing("C1", c, PAPER, why.clone()))
            .collect();
    };
    let acc: Vec<String> = layers
        .iter()
        .map(|(l, s)| format!("{l}: {}", fmt(s.median)))
        .collect();
    let (best_layer, best) = layers
        .iter()
        .max_by(|a, b| a.1.median.total_cmp(&b.1.median))
        .map(|(l, s)| (*l, s.median))
        .expect("a probe job has layers");
    let Some(embedding) = layers.get(&0).map(|s| s.median) else {
        return vec![Check::missing(
            "C1",
            claims[0],
            PAPER,
            "no probe of layer 0 (the embedding)".into(),
        )];
    };
    vec![
        Check {
            id: "C1",
            claim: claims[0].into(),
            paper: PAPER,
            measured: format!(
                "best held-out accuracy {} at layer {best_layer} (chance or majority {}; by \
                 layer {})",
                fmt(best),
                fmt(chance),
                acc.join(", ")
            ),
            threshold: format!("≥ chance or majority + {}", t::PROBE_ABOVE_CHANCE),
            verdict: Verdict::of(best >= chance + t::PROBE_ABOVE_CHANCE),
        },
        Check {
            id: "C1",
            claim: claims[1].into(),
            paper: PAPER,
            measured: format!(
                "best layer {best_layer} of {depth}, {} vs {} at the embedding",
                fmt(best),
                fmt(embedding)
            ),
            threshold: format!(
                "best layer ≥ L/2 = {}, ≥ embedding + {}",
                depth / 2,
                t::PROBE_PAST_EMBEDDING
            ),
            verdict: Verdict::of(
                best_layer >= depth / 2 && best >= embedding + t::PROBE_PAST_EMBEDDING,
            ),
        },
    ]
}

/// The controllers' task (`control.task`, by default the post-training task) as colours, so
/// that `post` and the same colours written out are one task.
fn control_task(config: &crate::Config) -> Option<crate::env::Task> {
    let rules = config.env.rules();
    crate::stages::one_task(rules.as_ref(), "control.task", &config.control.task).ok()
}

/// The first subgoal transition of the controllers' task that pretraining never shows, as the
/// `g->h` key of [`crate::eval::RolloutStats::transitions`].
pub fn first_unseen_transition(config: &crate::Config) -> Option<String> {
    let rules = config.env.rules();
    let labels = |t: &[u8]| rules.subgoal_labels(t);
    let pretrain = rules.tasks(&config.data.tasks).ok()?;
    let seen = transitions(pretrain.iter().map(Vec::as_slice), labels);
    let task = control_task(config)?;
    rules
        .subgoal_labels(&task)
        .windows(2)
        .find(|w| !seen.contains(&(w[0], w[1])))
        .map(|w| format!("{}->{}", w[0], w[1]))
}

/// The fraction of episodes of a rollout that completed transition `key`.
fn transition_rate(stats: &serde_json::Value, key: &str) -> Option<f64> {
    let episodes = number(stats, "episodes").filter(|&e| e > 0.0)?;
    // A transition never started is absent from the map: none completed.
    let completed = stats.get("transitions")?[key][1].as_f64().unwrap_or(0.0);
    Some(completed / episodes)
}

/// Per position k of a rollout's chain of subgoals, the fraction of the episodes able to make
/// the k-th choice that made it: of every episode for k = 0, of those that completed subgoal
/// k − 1 after that (None where none did). `positions` long; None for a summary without the
/// chain counts (written before they were kept).
fn chain_rates(stats: &serde_json::Value, positions: usize) -> Option<Vec<Option<f64>>> {
    let episodes = number(stats, "episodes").filter(|&e| e > 0.0)?;
    let chain = stats.get("chain")?.as_array()?;
    let at = |k: usize, i: usize| chain.get(k).and_then(|c| c[i].as_f64()).unwrap_or(0.0);
    Some(
        (0..positions)
            .map(|k| {
                let able = if k == 0 { episodes } else { at(k - 1, 1) };
                (able > 0.0).then(|| at(k, 0) / able)
            })
            .collect(),
    )
}

/// [`chain_rates`] over jobs: per position, the statistics of the positions some job defines.
fn chain_stats(rates: &[Vec<Option<f64>>], positions: usize) -> Vec<Option<Stat>> {
    (0..positions)
        .map(|k| Stat::of(&rates.iter().filter_map(|r| r[k]).collect::<Vec<_>>()))
        .collect()
}

/// Controllers per layer: (first unseen transition rate, post success) medians, the
/// uncontrolled rate, the transition and the depth; and where the chains of subgoals break.
pub struct ControlLayers {
    /// The task's first unseen transition (None: the task has none; `rate` is then empty).
    pub transition: Option<String>,
    pub rate: BTreeMap<usize, Stat>,
    pub success: BTreeMap<usize, Stat>,
    /// The uncontrolled base's rate of that transition (None without one, or without the
    /// uncontrolled rollouts).
    pub uncontrolled: Option<Stat>,
    pub depth: usize,
    /// The task's subgoal labels, in order.
    pub subgoals: Vec<u8>,
    /// Per layer, [`chain_rates`] per position of the task, over jobs (empty where no summary
    /// has the chain counts).
    pub chain: BTreeMap<usize, Vec<Option<Stat>>>,
    /// The same for the uncontrolled base.
    pub uncontrolled_chain: Vec<Option<Stat>>,
}

/// What the control jobs measured, per controlled layer, pooled over every condition (the
/// claims' reading: the paper's sweeps have one) on one task: the first job's whose controllers
/// face a transition pretraining never shows, else the first job's. A sweep that also runs
/// controllers on seen subgoals (sweeps/cpu-ctrl-layers.toml) would otherwise pool another
/// task's success and transitions into C2.
pub fn control_layers(sweep: &Sweep) -> Option<ControlLayers> {
    let jobs = sweep.finished("control");
    let (first, _) = jobs
        .iter()
        .find(|(job, _)| first_unseen_transition(&job.config).is_some())
        .or(jobs.first())?;
    let task = control_task(&first.config);
    control_layers_of(
        jobs.into_iter()
            .filter(|(job, _)| control_task(&job.config) == task)
            .collect(),
    )
}

/// [`control_layers`] per condition of the runs (their labels but the seed), in plan order: a
/// sweep over base settings (sweeps/cpu-bases.toml) has one set of controllers per setting.
pub fn control_conditions(sweep: &Sweep) -> Vec<(String, ControlLayers)> {
    let mut groups: Vec<(String, Vec<(JobView, &serde_json::Value)>)> = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    for run in sweep.runs() {
        let Some(job) = sweep.plan.job_of(run.run, "control") else {
            continue;
        };
        let Some(summary) = sweep.summaries.get(&job.id) else {
            continue;
        };
        if !seen.insert(job.id.clone()) {
            continue;
        }
        let entry = (sweep.view(job), summary);
        match groups.iter_mut().find(|(c, _)| *c == run.condition) {
            Some((_, jobs)) => jobs.push(entry),
            None => groups.push((run.condition.clone(), vec![entry])),
        }
    }
    groups
        .into_iter()
        .filter_map(|(c, jobs)| Some((c, control_layers_of(jobs)?)))
        .collect()
}

fn control_layers_of(jobs: Vec<(JobView, &serde_json::Value)>) -> Option<ControlLayers> {
    let (job, _) = jobs.first()?;
    let key = first_unseen_transition(&job.config);
    let rate = match &key {
        Some(key) => by_layer(&jobs, |_, l| transition_rate(&l["post"], key)),
        None => BTreeMap::new(),
    };
    let success = by_layer(&jobs, |_, l| number(&l["post"], "success_rate"));
    let uncontrolled: Vec<f64> = key.as_ref().map_or(vec![], |key| {
        jobs.iter()
            .filter_map(|(_, s)| transition_rate(&s["uncontrolled_post"], key))
            .collect()
    });
    let stats =
        |m: BTreeMap<usize, Vec<f64>>| m.into_iter().map(|(l, v)| (l, stat_of(&v))).collect();
    let task = control_task(&job.config)?;
    let subgoals = job.config.env.rules().subgoal_labels(&task);
    let k = subgoals.len();
    let chains = by_layer(&jobs, |_, l| chain_rates(&l["post"], k));
    let uncontrolled_chain: Vec<_> = jobs
        .iter()
        .filter_map(|(_, s)| chain_rates(&s["uncontrolled_post"], k))
        .collect();
    if rate.is_empty() && success.is_empty() {
        return None;
    }
    Some(ControlLayers {
        transition: key,
        rate: stats(rate),
        success: stats(success),
        uncontrolled: Stat::of(&uncontrolled),
        depth: job.config.base.layers,
        chain: chains
            .into_iter()
            .map(|(l, r)| (l, chain_stats(&r, k)))
            .collect(),
        uncontrolled_chain: if uncontrolled_chain.is_empty() {
            vec![]
        } else {
            chain_stats(&uncontrolled_chain, k)
        },
        subgoals,
    })
}

fn c2(sweep: &Sweep) -> Vec<Check> {
    const PAPER: &str = "Fig. 4: post-training success 0.2–0.6, best at mid-depth";
    let claims = [
        "a linear controller at L/2 steers the frozen model through an unseen transition",
        "mid-depth control beats control at the last layer",
    ];
    let c = control_layers(sweep);
    let steering = c.as_ref().and_then(|c| {
        let transition = c.transition.as_ref()?;
        Some((c, transition, c.uncontrolled.as_ref()?))
    });
    let Some((c, transition, uncontrolled)) = steering else {
        let jobs = sweep.finished("control");
        let why = match jobs.first() {
            None => absent(sweep, "control"),
            Some((job, _)) if first_unseen_transition(&job.config).is_none() => format!(
                "control.task = {} has no subgoal transition absent from pretraining",
                job.config.control.task
            ),
            Some(_) => {
                "no control summary has the uncontrolled rollout with its episodes and transitions"
                    .into()
            }
        };
        return claims
            .iter()
            .map(|x| Check::missing("C2", x, PAPER, why.clone()))
            .collect();
    };
    let mid = c.depth / 2;
    let show = |l: usize| {
        let at =
            |m: &BTreeMap<usize, Stat>| m.get(&l).map_or("–".into(), |s| s.show(Spread::Iqr));
        format!(
            "layer {l}: {} take {} (post success {})",
            at(&c.rate),
            transition,
            at(&c.success)
        )
    };
    let mut out = Vec::new();
    match c.rate.get(&mid) {
        None => out.push(Check::missing(
            "C2",
            claims[0],
            PAPER,
            format!("no controller at L/2 = {mid} (set control.layers)"),
        )),
        Some(r) => out.push(Check {
            id: "C2",
            claim: claims[0].into(),
            paper: PAPER,
            measured: format!("{}; uncontrolled {}", show(mid), fmt(uncontrolled.median)),
            threshold: format!(
                "≥ {} of episodes and ≥ {}× uncontrolled",
                t::STEER_MIN_RATE,
                t::STEER_FACTOR
            ),
            verdict: Verdict::of(
                r.median >= t::STEER_MIN_RATE && r.median >= t::STEER_FACTOR * uncontrolled.median,
            ),
        }),
    }
    match (c.rate.get(&mid), c.rate.get(&c.depth)) {
        (Some(m), Some(last)) => out.push(Check {
            id: "C2",
            claim: claims[1].into(),
            paper: PAPER,
            measured: format!("{}; {}", show(mid), show(c.depth)),
            threshold: "L/2 > L".into(),
            verdict: Verdict::of(m.median > last.median),
        }),
        _ => out.push(Check::missing(
            "C2",
            claims[1],
            PAPER,
            format!(
                "needs controllers at L/2 = {mid} and L = {} (set control.layers)",
                c.depth
            ),
        )),
    }
    out
}

/// A finished meta job as the analysis uses it.
#[derive(Clone, Debug)]
pub struct MetaRun {
    pub id: String,
    pub family: Family,
    pub alpha: f64,
    pub seed: u64,
    pub distortion: f64,
    pub rate: f64,
    pub f1: f64,
    pub switches: f64,
    pub true_switches: f64,
    pub ambiguous: f64,
    /// The controlled layer and the base model's depth L.
    pub layer: usize,
    pub depth: usize,
}

impl MetaRun {
    /// Switching subgoal-aligned by measurement ([`thresholds::ALIGNED_F1`]).
    pub fn aligned(&self) -> bool {
        self.f1 >= t::ALIGNED_F1
    }
}

/// Every finished meta job, and every compile job as [`Family::Compile`] (its α is α_z); a
/// summary that lacks a metric is left out.
pub fn meta_runs(sweep: &Sweep) -> Vec<MetaRun> {
    let metas = sweep.finished("meta").into_iter().map(|(job, s)| {
        let c = &job.config;
        let labels = (Family::of(c), c.meta.kl_weight, c.meta.seed, c.meta.layer);
        (job.id.clone(), labels, c.base.layers, s)
    });
    let compiles = sweep.finished("compile").into_iter().map(|(job, s)| {
        let c = &job.config.compile;
        let labels = (Family::Compile, c.kl_z, c.seed, c.layer);
        (job.id.clone(), labels, job.config.base.layers, s)
    });
    metas
        .chain(compiles)
        .filter_map(|(id, (family, alpha, seed, layer), depth, s)| {
            let m = |k: &str| number(s, &format!("metrics.{k}"));
            Some(MetaRun {
                id,
                family,
                alpha,
                seed,
                distortion: m("distortion")?,
                rate: m("rate")?,
                f1: m("f1")?,
                switches: m("switches_per_trajectory")?,
                true_switches: m("true_switches_per_trajectory")?,
                ambiguous: m("beta_ambiguous")?,
                layer,
                depth,
            })
        })
        .collect()
}

/// The α values of `runs` of `family`, ascending, each with its runs.
pub fn by_alpha(runs: &[MetaRun], family: Family) -> Vec<(f64, Vec<&MetaRun>)> {
    alphas(runs.iter().filter(|r| r.family == family))
}

/// The α values of `runs`, ascending, each with its runs.
pub fn alphas<'a>(runs: impl Iterator<Item = &'a MetaRun>) -> Vec<(f64, Vec<&'a MetaRun>)> {
    let mut out: Vec<(f64, Vec<&MetaRun>)> = Vec::new();
    for r in runs {
        match out.iter_mut().find(|(a, _)| *a == r.alpha) {
            Some((_, v)) => v.push(r),
            None => out.push((r.alpha, vec![r])),
        }
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    out
}

/// The median of `f` over `runs`.
fn median<T>(runs: &[T], f: impl Fn(&T) -> f64) -> Stat {
    stat_of(&runs.iter().map(f).collect::<Vec<_>>())
}

/// The α C3 (and C4, C6 where internal RL runs several) is checked at: the one internal RL
/// used on the frozen base (the sweep's operating point), or of several the one with the best
/// median F1; else the α with the best median F1 (an α grid without RL: the paper's reading is
/// that a wide range of α lands in the aligned region, so the best one stands for it); with the
/// reason.
fn operating_alpha(sweep: &Sweep, frozen: &[(f64, Vec<&MetaRun>)]) -> Option<(f64, &'static str)> {
    let rl_alphas: Vec<f64> = sweep
        .plan
        .jobs
        .iter()
        .filter(|j| j.stage() == "rl")
        .map(|j| sweep.plan.job_config(j))
        .filter(|c| RlKind::of(c) == RlKind::Internal(Family::Frozen))
        .map(|c| c.meta.kl_weight)
        .collect();
    let with_rl: Vec<&(f64, Vec<&MetaRun>)> = frozen
        .iter()
        .filter(|(a, _)| rl_alphas.contains(a))
        .collect();
    let best = |of: &[&(f64, Vec<&MetaRun>)]| {
        of.iter()
            .max_by(|a, b| {
                median(&a.1, |r| r.f1)
                    .median
                    .total_cmp(&median(&b.1, |r| r.f1).median)
            })
            .map(|(a, _)| *a)
    };
    match with_rl.len() {
        0 => best(&frozen.iter().collect::<Vec<_>>()).map(|a| (a, "the α with the best median F1")),
        1 => Some((with_rl[0].0, "the α internal RL uses")),
        _ => best(&with_rl).map(|a| (a, "of the α internal RL uses, the best median F1")),
    }
}

/// The operating α ([`operating_alpha`]) of the frozen runs at L/2 where the layer varies.
fn operating_alpha_of(sweep: &Sweep) -> Option<f64> {
    let runs = at_paper_layer(meta_runs(sweep));
    operating_alpha(sweep, &by_alpha(&runs, Family::Frozen)).map(|(a, _)| a)
}

/// Whether `values` hold more than one distinct value.
pub fn varies<T: PartialEq>(mut values: impl Iterator<Item = T>) -> bool {
    match values.next() {
        Some(first) => values.any(|v| v != first),
        None => false,
    }
}

fn c3(sweep: &Sweep) -> Vec<Check> {
    const PAPER: &str = "Fig. 6, A3: switches at the subgoal changes, β ≈ 0 or 1";
    let claims = [
        "β is aligned with the subgoal switches, without labels (frozen base)",
        "β is sparse",
        "β is quasi-binary",
    ];
    let all = meta_runs(sweep);
    let read = all.len();
    let runs = at_paper_layer(all);
    let frozen = by_alpha(&runs, Family::Frozen);
    let Some((alpha, why)) = operating_alpha(sweep, &frozen) else {
        let why = if sweep.finished("meta").is_empty() {
            absent(sweep, "meta")
        } else {
            "no frozen-base metacontroller with learned switching (at L/2 where the layer \
             varies)"
                .to_string()
                + &dropped(sweep, "meta", read)
        };
        return claims
            .iter()
            .map(|c| Check::missing("C3", c, PAPER, why.clone()))
            .collect();
    };
    let at = &frozen
        .iter()
        .find(|(a, _)| *a == alpha)
        .expect("chosen above")
        .1;
    let f1 = median(at, |r| r.f1);
    let switches = median(at, |r| r.switches);
    let truth = median(at, |r| r.true_switches).median;
    let ambiguous = median(at, |r| r.ambiguous);
    let head = format!("α = {alpha} ({why}), n = {}:", at.len());
    vec![
        Check {
            id: "C3",
            claim: claims[0].into(),
            paper: PAPER,
            measured: format!("{head} boundary F1 {}", f1.show(Spread::Iqr)),
            threshold: format!("median F1 ≥ {}", t::ALIGNED_F1),
            verdict: Verdict::of(f1.median >= t::ALIGNED_F1),
        },
        Check {
            id: "C3",
            claim: claims[1].into(),
            paper: PAPER,
            measured: format!(
                "{head} {} switches per trajectory ({} true changes + the first step)",
                switches.show(Spread::Iqr),
                fmt(truth)
            ),
            threshold: format!("≤ true + 1 + {}", t::SPARSE_EXTRA_SWITCHES),
            verdict: Verdict::of(switches.median <= truth + 1.0 + t::SPARSE_EXTRA_SWITCHES),
        },
        Check {
            id: "C3",
            claim: claims[2].into(),
            paper: PAPER,
            measured: format!(
                "{head} {} of β values in [0.1, 0.9]",
                ambiguous.show(Spread::Iqr)
            ),
            threshold: format!("≤ {}", t::QUASI_BINARY_AMBIGUOUS),
            verdict: Verdict::of(ambiguous.median <= t::QUASI_BINARY_AMBIGUOUS),
        },
    ]
}

/// A finished rl job as the analysis uses it.
#[derive(Clone, Debug)]
pub struct RlRun {
    pub id: String,
    pub kind: RlKind,
    pub task: String,
    /// Episodes actually trained (the summary's, not the configured budget).
    pub episodes: usize,
    pub seed: u64,
    /// (episodes, success) per logged iteration.
    pub curve: Vec<(f64, f64)>,
    pub initial: f64,
    pub last: f64,
    /// Subgoals per episode of the best constant code per layout (the rl stage's code search:
    /// how far the codes alone can steer, graded where every success rate is 0); None for
    /// raw-action RL and runs without the search.
    pub best_code_subgoals: Option<f64>,
    /// The steered layer and the α (`meta.kl_weight`, or CompILE's α_z) of the codes' model;
    /// None for raw-action RL.
    pub steering: Option<(usize, f64)>,
    /// The base model's depth L.
    pub depth: usize,
}

/// Every finished rl job.
pub fn rl_runs(sweep: &Sweep) -> Vec<RlRun> {
    sweep
        .finished("rl")
        .into_iter()
        .filter_map(|(job, s)| {
            let curve: Vec<(f64, f64)> = s["curve"]["points"]
                .as_array()?
                .iter()
                .filter_map(|p| Some((p[0].as_f64()?, p[1].as_f64()?)))
                .collect();
            // A run that logged nothing measured nothing (its `initial` and `last` default to 0).
            if curve.is_empty() {
                return None;
            }
            Some(RlRun {
                id: job.id.clone(),
                kind: RlKind::of(&job.config),
                task: job.config.rl.task.clone(),
                episodes: number(s, "episodes")? as usize,
                seed: job.config.rl.seed,
                curve,
                initial: number(s, "curve.initial")?,
                last: number(s, "curve.last")?,
                best_code_subgoals: number(s, "code_search.best_subgoals"),
                steering: steering(&job.config),
                depth: job.config.base.layers,
            })
        })
        .collect()
}

/// The layer and α of the model whose codes an rl job's policy chooses.
fn steering(config: &crate::Config) -> Option<(usize, f64)> {
    match RlKind::of(config) {
        RlKind::Raw => None,
        RlKind::Internal(Family::Compile) => Some((config.compile.layer, config.compile.kl_z)),
        RlKind::Internal(_) => Some((config.meta.layer, config.meta.kl_weight)),
    }
}

/// The runs C4 and C6 compare: those on the post-training task ([`crate::stages::rl`]'s
/// `post`), grouped by kind. Of a kind whose runs steer several layers, those at L/2 (the
/// paper's layer); of one whose runs use several α, those at the operating α when it has any.
fn post_task_runs(sweep: &Sweep) -> BTreeMap<RlKind, Vec<RlRun>> {
    let mut out: BTreeMap<RlKind, Vec<RlRun>> = BTreeMap::new();
    for r in rl_runs(sweep).into_iter().filter(|r| r.task == "post") {
        out.entry(r.kind).or_default().push(r);
    }
    let operating = operating_alpha_of(sweep);
    for runs in out.values_mut() {
        if varies(runs.iter().filter_map(|r| r.steering.map(|s| s.0))) {
            runs.retain(|r| r.steering.is_some_and(|(l, _)| l == r.depth / 2));
        }
        let alpha = |r: &RlRun| r.steering.map(|s| s.1);
        if varies(runs.iter().map(alpha))
            && let Some(a) = operating
            && runs.iter().any(|r| alpha(r) == Some(a))
        {
            runs.retain(|r| alpha(r) == Some(a));
        }
    }
    out.retain(|_, runs| !runs.is_empty());
    out
}

/// " at layer l, α = a" when every run of `runs` steers the same layer with the same α.
fn steered_at(runs: &[&RlRun]) -> String {
    match runs.first().and_then(|r| r.steering) {
        Some((l, a)) if runs.iter().all(|r| r.steering == Some((l, a))) => {
            format!(" at layer {l}, α = {a}")
        }
        _ => String::new(),
    }
}

fn c4(sweep: &Sweep) -> Vec<Check> {
    const PAPER: &str =
        "Fig. 8, A5: internal RL succeeds; every baseline fails within 10⁶ episodes";
    let runs = post_task_runs(sweep);
    let rows = [
        (
            RlKind::Internal(Family::Frozen),
            "internal RL solves the sparse-reward post-training task",
        ),
        (RlKind::Raw, "raw-action RL does not"),
        (
            RlKind::Internal(Family::Forced),
            "internal RL with forced switching (β ≡ 1) does not",
        ),
        (
            RlKind::Internal(Family::Cotrained),
            "internal RL on a co-trained metacontroller does not",
        ),
        (
            RlKind::Internal(Family::Compile),
            "internal RL on CompILE's codes does not",
        ),
    ];
    // The baselines are compared on the budget internal RL had.
    let budget = runs
        .get(&rows[0].0)
        .and_then(|v| v.first())
        .map(|r| r.episodes);
    rows.iter()
        .enumerate()
        .map(|(i, (kind, claim))| {
            let same: Vec<&RlRun> = runs
                .get(kind)
                .into_iter()
                .flatten()
                .filter(|r| budget.is_none_or(|b| r.episodes == b))
                .collect();
            if same.is_empty() {
                let why = if !sweep.plans("rl") {
                    absent(sweep, "rl")
                } else {
                    format!(
                        "no finished {} run on the post task at this budget (at L/2 where the \
                         layer varies)",
                        kind.name()
                    ) + &dropped(sweep, "rl", rl_runs(sweep).len())
                };
                return Check::missing("C4", claim, PAPER, why);
            }
            let last = median(&same, |r| r.last);
            let measured = format!(
                "final success {} (n = {}{}) after {} episodes",
                last.show(Spread::Iqr),
                same.len(),
                steered_at(&same),
                same[0].episodes
            );
            let (threshold, pass) = if i == 0 {
                (
                    format!("median ≥ {}", t::RL_SOLVED),
                    last.median >= t::RL_SOLVED,
                )
            } else {
                (
                    format!("median ≤ {}", t::RL_FAILED),
                    last.median <= t::RL_FAILED,
                )
            };
            Check {
                id: "C4",
                claim: (*claim).into(),
                paper: PAPER,
                measured,
                threshold,
                verdict: Verdict::of(pass),
            }
        })
        .collect()
}

/// The runs of one frontier: one family, at one controlled layer when the sweep varies it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct FrontierGroup {
    pub family: Family,
    /// The controlled layer; None when every run controls the same one.
    pub layer: Option<usize>,
}

impl FrontierGroup {
    /// Whether `run` belongs to the group.
    pub fn contains(&self, run: &MetaRun) -> bool {
        run.family == self.family && self.layer.is_none_or(|l| l == run.layer)
    }

    /// The name used in tables and legends.
    pub fn name(&self) -> String {
        match self.layer {
            Some(l) => format!("{}, layer {l}", self.family.name()),
            None => self.family.name().into(),
        }
    }
}

/// Each group's fitted frontier over its runs' (distortion, rate) points (per layer where the
/// sweep varies `meta.layer`).
pub fn frontiers(
    runs: &[MetaRun],
) -> Vec<(FrontierGroup, Result<Frontier, frontier::FrontierError>)> {
    let layered = varies(runs.iter().map(|r| r.layer));
    let mut groups: Vec<FrontierGroup> = runs
        .iter()
        .map(|r| FrontierGroup {
            family: r.family,
            layer: layered.then_some(r.layer),
        })
        .collect();
    groups.sort();
    groups.dedup();
    groups
        .into_iter()
        .map(|g| {
            let points: Vec<(f64, f64)> = runs
                .iter()
                .filter(|r| g.contains(r))
                .map(|r| (r.distortion, r.rate))
                .collect();
            (g, frontier::fit(&points))
        })
        .collect()
}

/// The runs C3 and C5 read: all of them, or those at L/2 (the paper's layer, Tables A9–A10)
/// when the sweep varies the controlled layer.
fn at_paper_layer(runs: Vec<MetaRun>) -> Vec<MetaRun> {
    if !varies(runs.iter().map(|r| r.layer)) {
        return runs;
    }
    runs.into_iter()
        .filter(|r| r.layer == r.depth / 2)
        .collect()
}

fn c5(sweep: &Sweep) -> Vec<Check> {
    const PAPER: &str = "Fig. 7: a horizontal gap before the ★ runs; co-training collapses";
    let claims = [
        "frozen base: the rate–distortion curve has a subgoal-aligned region",
        "frozen base: the largest slope discontinuity of the frontier is at an aligned run",
        "co-training collapses to one switch for most α",
    ];
    let all = meta_runs(sweep);
    let read = all.len();
    let runs = at_paper_layer(all);
    let frozen = by_alpha(&runs, Family::Frozen);
    let mut out = Vec::new();
    if frozen.len() < 2 {
        let why = if sweep.finished("meta").is_empty() {
            absent(sweep, "meta")
        } else {
            format!("needs ≥ 2 α on the frozen base, has {}", frozen.len())
                + &dropped(sweep, "meta", read)
        };
        out.push(Check::missing("C5", claims[0], PAPER, why.clone()));
        out.push(Check::missing("C5", claims[1], PAPER, why));
    } else {
        let aligned: Vec<String> = frozen
            .iter()
            .filter(|(_, rs)| median(rs, |r| r.f1).median >= t::ALIGNED_F1)
            .map(|(a, _)| fmt(*a))
            .collect();
        out.push(Check {
            id: "C5",
            claim: claims[0].into(),
            paper: PAPER,
            measured: format!(
                "aligned α (median F1 ≥ {}): {} of {} swept",
                t::ALIGNED_F1,
                if aligned.is_empty() {
                    "none".into()
                } else {
                    aligned.join(", ")
                },
                frozen.len()
            ),
            threshold: "≥ 1 aligned α".into(),
            verdict: Verdict::of(!aligned.is_empty()),
        });
        let frozen_runs: Vec<MetaRun> = runs
            .iter()
            .filter(|r| r.family == Family::Frozen)
            .cloned()
            .collect();
        let (_, fit) = frontiers(&frozen_runs)
            .into_iter()
            .next()
            .expect("frozen runs make one group");
        out.push(match fit.map(|f| f.largest_kink()) {
            Err(e) => Check::missing("C5", claims[1], PAPER, format!("frontier fit: {e}")),
            Ok(None) => Check::missing(
                "C5",
                claims[1],
                PAPER,
                "the frozen frontier has fewer than 3 knots".into(),
            ),
            Ok(Some(k)) => {
                let at = frozen_runs
                    .iter()
                    .find(|r| r.distortion == k.x && r.rate <= k.y + 1e-9 * k.y.abs().max(1.0))
                    .or_else(|| {
                        frozen_runs.iter().min_by(|a, b| {
                            (a.distortion - k.x)
                                .abs()
                                .total_cmp(&(b.distortion - k.x).abs())
                        })
                    });
                let at = at.expect("a frontier has points");
                Check {
                    id: "C5",
                    claim: claims[1].into(),
                    paper: PAPER,
                    measured: format!(
                        "slope {} → {} at distortion {}, rate {} (α = {}, seed {}, F1 {})",
                        fmt(k.left),
                        fmt(k.right),
                        fmt(k.x),
                        fmt(k.y),
                        at.alpha,
                        at.seed,
                        fmt(at.f1)
                    ),
                    threshold: format!("that run's F1 ≥ {}", t::ALIGNED_F1),
                    verdict: Verdict::of(at.aligned()),
                }
            }
        });
    }
    let cotrain: Vec<_> = by_alpha(&runs, Family::Cotrained)
        .into_iter()
        .filter(|(a, _)| *a > 0.0)
        .collect();
    if cotrain.is_empty() {
        out.push(Check::missing(
            "C5",
            claims[2],
            PAPER,
            "no co-trained metacontroller at α > 0".into(),
        ));
    } else {
        let switches: Vec<(f64, f64)> = cotrain
            .iter()
            .map(|(a, rs)| (*a, median(rs, |r| r.switches).median))
            .collect();
        let collapsed = switches
            .iter()
            .filter(|(_, s)| *s <= t::COLLAPSED_SWITCHES)
            .count();
        let share = collapsed as f64 / cotrain.len() as f64;
        let by_alpha: Vec<String> = switches
            .iter()
            .map(|(a, s)| format!("{}: {s:.2}", fmt(*a)))
            .collect();
        out.push(Check {
            id: "C5",
            claim: claims[2].into(),
            paper: PAPER,
            measured: format!(
                "{collapsed} of {} α > 0 collapsed to ≤ {} switches/trajectory (median by α, {})",
                cotrain.len(),
                t::COLLAPSED_SWITCHES,
                by_alpha.join(", ")
            ),
            threshold: format!("> {} of α", t::COLLAPSED_MOST),
            verdict: Verdict::of(share > t::COLLAPSED_MOST),
        });
    }
    out
}

fn c6(sweep: &Sweep) -> Vec<Check> {
    const PAPER: &str = "Fig. A5: forced switching starts above chance, then stays flat";
    let claims = [
        "forced switching starts with a success above chance",
        "forced switching does not improve",
    ];
    let runs = post_task_runs(sweep);
    let Some(forced) = runs.get(&RlKind::Internal(Family::Forced)) else {
        let why = if sweep.plans("rl") {
            "no finished internal-RL run on a forced-switch metacontroller (post task)".to_string()
                + &dropped(sweep, "rl", rl_runs(sweep).len())
        } else {
            absent(sweep, "rl")
        };
        return claims
            .iter()
            .map(|c| Check::missing("C6", c, PAPER, why.clone()))
            .collect();
    };
    let initial = median(forced, |r| r.initial);
    let gain = median(forced, |r| r.last - r.initial);
    vec![
        Check {
            id: "C6",
            claim: claims[0].into(),
            paper: PAPER,
            measured: format!(
                "first-iteration success {} (n = {}{})",
                initial.show(Spread::Iqr),
                forced.len(),
                steered_at(&forced.iter().collect::<Vec<_>>())
            ),
            threshold: format!("median > {} (chance ≈ 1e-6)", t::FORCED_START),
            verdict: Verdict::of(initial.median > t::FORCED_START),
        },
        Check {
            id: "C6",
            claim: claims[1].into(),
            paper: PAPER,
            measured: format!("final − first success {}", gain.show(Spread::Iqr)),
            threshold: format!("median ≤ {}", t::FORCED_GAIN),
            verdict: Verdict::of(gain.median <= t::FORCED_GAIN),
        },
    ]
}
