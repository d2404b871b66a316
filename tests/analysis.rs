//! The analysis on stores whose summaries are written by hand: aggregation against a hand
//! computation, every claim check passing on a store built to satisfy it, failing on one
//! doctored to violate it and NOT MEASURED without its stage; degenerate stores; the report's
//! figures as XML.

use serde_json::{Value, json};
use std::path::Path;
use tempo::analysis::claims::{Check, Verdict, check};
use tempo::analysis::report::write;
use tempo::analysis::runs::{Family, RlKind, Sweep};
use tempo::analysis::table::{Column, Spread, Stat, aggregate, quantile};
use tempo::stages::Config;
use tempo::sweep::plan::{JobSpec as Job, plan};
use tempo::sweep::{Store, SweepSpec, registry_for};

/// The claims sweep's shape at the ci preset: probes, controllers at 0, 2, 4, three α on the
/// frozen base and co-trained, forced switching and the four RL groups, 3 seeds.
const SWEEP: &str = r#"
name = "doctored"
preset = "ci"
stages = ["data", "base", "probe", "control", "meta"]
seeds = [0, 1, 2]
seed_keys = ["meta.seed", "rl.seed"]
[set]
control.layers = [0, 2, 4]
[grid]
meta.kl_weight = [0, 0.17, 1]
[ablations.frozen]
[ablations.cotrain]
meta.base = "cotrain"
[ablations.forced]
meta.kl_weight = 0.17
meta.forced_switch = true
[ablations.internal]
stages = ["rl"]
meta.kl_weight = 0.17
[ablations.internal-forced]
stages = ["rl"]
meta.kl_weight = 0.17
meta.forced_switch = true
[ablations.internal-cotrain]
stages = ["rl"]
meta.kl_weight = 0.17
meta.base = "cotrain"
[ablations.raw]
stages = ["rl"]
meta.kl_weight = 0.17
rl.method = "raw"
[[exclude]]
ablation = "cotrain"
"meta.kl_weight" = 0
"#;

/// Makes a store of `text` in `dir` whose finished jobs have the summaries `summary` returns
/// (None: the job is not finished).
fn store(dir: &Path, text: &str, summary: impl Fn(&Job) -> Option<Value>) -> Sweep {
    let spec = SweepSpec::parse(Path::new("doctored.toml"), text.to_string()).unwrap();
    let registry = registry_for(&spec);
    let plan = plan(&spec, &registry, &[]).unwrap();
    let root = dir.join(&plan.name);
    let store = Store::open(&root).unwrap();
    store.save_plan(&plan, text).unwrap();
    for i in 0..plan.jobs.len() {
        let job = plan.spec(i, &registry).unwrap();
        if let Some(s) = summary(&job) {
            let d = root.join("jobs").join(&job.id);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("summary.json"), s.to_string()).unwrap();
        }
    }
    Sweep::open(&root).unwrap()
}

fn rollout(episodes: f64, success: f64, first_transition: f64) -> Value {
    json!({
        "episodes": episodes,
        "success_rate": success,
        "transitions": { "0->1": [episodes, first_transition * episodes] },
        // Every episode completes the first subgoal, `first_transition` of them the second,
        // none the third.
        "chain": [[episodes, episodes], [first_transition * episodes, first_transition * episodes]],
    })
}

/// Summaries that satisfy every claim (the paper's picture).
fn paper_like(job: &Job) -> Option<Value> {
    let c: &Config = &job.config;
    Some(match job.stage.as_str() {
        "probe" => {
            let layers: Vec<Value> = [0.30, 0.40, 0.50, 0.55, 0.52]
                .iter()
                .enumerate()
                .map(|(l, a)| json!({"layer": l, "val_acc": a}))
                .collect();
            json!({"chance": 0.25, "layers": layers})
        }
        "control" => {
            let layers: Vec<Value> = [(0, 0.2), (2, 0.5), (4, 0.1)]
                .iter()
                .map(|(l, r)| json!({"layer": l, "post": rollout(500.0, r / 2.0, *r)}))
                .collect();
            json!({"uncontrolled_post": rollout(500.0, 0.0, 0.01), "layers": layers})
        }
        "meta" => {
            let a = c.meta.kl_weight;
            let seed = c.meta.seed as f64;
            let (f1, switches) = match Family::of(c) {
                Family::Frozen if a == 0.17 => (0.99, 3.0),
                Family::Frozen => (0.3, if a == 0.0 { 6.0 } else { 1.0 }),
                Family::Cotrained => (0.0, 1.0),
                Family::Forced => (0.12, 30.0),
                Family::Compile => unreachable!("a meta job is never CompILE"),
            };
            // The frozen curve: a steep drop to the aligned runs, then a shallow tail.
            let (d, r) = match (Family::of(c), a) {
                (Family::Frozen, 0.0) => (0.25, 30.0),
                (Family::Frozen, 1.0) => (0.40, 0.0),
                (Family::Frozen, _) => (0.29, 0.2),
                (_, a) => (0.5 + a, 1.0 - a),
            };
            json!({"metrics": {
                "distortion": d + 0.001 * seed, "rate": r + 0.001 * seed, "f1": f1,
                "switches_per_trajectory": switches, "true_switches_per_trajectory": 2.0,
                "beta_ambiguous": 0.05,
            }})
        }
        "rl" => {
            let (initial, last) = match RlKind::of(c) {
                RlKind::Internal(Family::Frozen) => (0.01, 0.8),
                RlKind::Internal(Family::Forced) => (0.02, 0.02),
                _ => (0.0, 0.0),
            };
            json!({"curve": {
                "points": [[0, initial], [6400, (initial + last) / 2.0], [12800, last]],
                "initial": initial, "last": last,
            }, "episodes": 12800})
        }
        _ => json!({}),
    })
}

/// A ci-preset sweep of data, base models and controllers over two seeds (each seeding base and
/// controllers), with these `[ablations.*]` tables.
fn control_sweep(ablations: &str) -> String {
    format!(
        "name = \"controls\"\npreset = \"ci\"\nstages = [\"data\", \"base\", \"control\"]\n\
         seeds = [0, 1]\nseed_keys = [\"base.seed\", \"control.seed\"]\n{ablations}"
    )
}

/// A store's summaries by job.
type Summaries = dyn Fn(&Job) -> Option<Value>;

fn verdicts(checks: &[Check], id: &str) -> Vec<Verdict> {
    checks
        .iter()
        .filter(|c| c.id == id)
        .map(|c| c.verdict)
        .collect()
}

/// Applies `f` to the summary of every job of `stage` for which `when` holds.
fn doctor(
    stage: &'static str,
    when: impl Fn(&Config) -> bool,
    f: impl Fn(&mut Value),
) -> impl Fn(&Job) -> Option<Value> {
    move |job| {
        let mut s = paper_like(job)?;
        if job.stage == stage && when(&job.config) {
            f(&mut s);
        }
        Some(s)
    }
}

#[test]
fn quantiles_and_aggregation_match_a_hand_computation() {
    assert_eq!(quantile(&[1.0, 2.0, 4.0], 0.5), 2.0);
    assert_eq!(quantile(&[1.0, 2.0, 4.0], 0.25), 1.5);
    let dir = tempfile::tempdir().unwrap();
    let text = "name = \"agg\"\npreset = \"ci\"\nstages = [\"meta\"]\nseeds = [0, 1, 2, 3]\n\
                seed_keys = [\"meta.seed\"]\n[grid]\nmeta.kl_weight = [0.1, 0.3]\n";
    let sweep = store(dir.path(), text, |job| {
        (job.stage == "meta").then(|| {
            let f1 = [0.1, 0.2, 0.4, 0.8][job.config.meta.seed as usize];
            let f1 = if job.config.meta.kl_weight == 0.3 {
                f1 + 1.0
            } else {
                f1
            };
            json!({"metrics": {"f1": f1}})
        })
    });
    let cols = [Column::new("F1", "meta", "metrics.f1")];
    let rows = aggregate(&sweep, &cols);
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0].condition, "meta.kl_weight=0.1");
    assert_eq!(rows[0].seeds, vec![0, 1, 2, 3]);
    let s: Stat = rows[0].cells[0].unwrap();
    // Sorted 0.1 0.2 0.4 0.8: median (0.2+0.4)/2, q25 at position 0.75, q75 at 2.25.
    let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
    assert!(close(s.median, 0.3), "{s:?}");
    assert!(close(s.q25, 0.175), "{s:?}");
    assert!(close(s.q75, 0.5), "{s:?}");
    assert!(close(s.mean, 0.375), "{s:?}");
    let sd =
        ((0.275f64.powi(2) + 0.175f64.powi(2) + 0.025f64.powi(2) + 0.425f64.powi(2)) / 4.0).sqrt();
    assert!(close(s.sd, sd), "{s:?}");
    assert!(close(rows[1].cells[0].unwrap().median, 1.3));
    assert_eq!(s.show(Spread::Iqr), "0.300 [0.175, 0.500]");
    assert_eq!(s.show(Spread::Sd), format!("0.375 ± {:.3}", sd));
}

#[test]
fn conditions_that_share_their_jobs_are_one_row_of_that_stage_table() {
    // An rl.task grid over three groups, raw-action RL sharing the frozen group's metacontroller
    // (as sweeps/rl-cpu-32k.toml): one meta row per metacontroller, one rl row per condition.
    let dir = tempfile::tempdir().unwrap();
    let text = "name = \"shared\"\npreset = \"ci\"\nstages = [\"meta\", \"rl\"]\n\
                seeds = [0, 1]\nseed_keys = [\"meta.seed\", \"rl.seed\"]\n\
                [grid]\nrl.task = [\"0-1-2-3\", \"post\"]\n[ablations.frozen]\n\
                [ablations.raw]\nrl.method = \"raw\"\n\
                [ablations.forced]\nmeta.forced_switch = true\n";
    let sweep = store(dir.path(), text, |job| {
        let c = &job.config;
        match job.stage.as_str() {
            "meta" => {
                let f1 = if c.meta.forced_switch { 0.1 } else { 0.9 } + 0.01 * c.meta.seed as f64;
                Some(json!({"metrics": {"f1": f1}}))
            }
            "rl" => Some(json!({"curve": {"last": 0.5 + 0.1 * c.rl.seed as f64}})),
            _ => None,
        }
    });
    let meta = aggregate(&sweep, &[Column::new("F1", "meta", "metrics.f1")]);
    let names: Vec<&str> = meta.iter().map(|r| r.condition.as_str()).collect();
    assert_eq!(
        names,
        ["ablation=\"frozen\" or \"raw\"", "ablation=\"forced\""]
    );
    for (row, centre) in meta.iter().zip([0.905, 0.105]) {
        assert_eq!(row.seeds, vec![0, 1], "{}", row.condition);
        let s = row.cells[0].unwrap();
        assert_eq!(
            s.n, 2,
            "{}: one value per metacontroller job",
            row.condition
        );
        assert!(
            (s.median - centre).abs() < 1e-12,
            "{}: {s:?}",
            row.condition
        );
    }
    let rl = aggregate(&sweep, &[Column::new("success", "rl", "curve.last")]);
    assert_eq!(rl.len(), 6);
    assert_eq!(rl[0].condition, "rl.task=\"0-1-2-3\", ablation=\"frozen\"");
    assert!(rl.iter().all(|r| r.cells[0].unwrap().n == 2));
}

#[test]
fn every_claim_passes_on_a_store_that_satisfies_it() {
    let dir = tempfile::tempdir().unwrap();
    let checks = check(&store(dir.path(), SWEEP, paper_like));
    for c in &checks {
        let expected = if c.claim.contains("CompILE") {
            Verdict::NotMeasured
        } else {
            Verdict::Pass
        };
        assert_eq!(c.verdict, expected, "{c:?}");
    }
    assert_eq!(checks.iter().filter(|c| c.id == "C4").count(), 5);
}

#[test]
fn each_claim_fails_on_a_store_doctored_to_violate_it() {
    let any = |_: &Config| true;
    let frozen = |c: &Config| Family::of(c) == Family::Frozen;
    let cases: Vec<(&str, Box<Summaries>)> = vec![
        // C1: the probes at chance everywhere.
        (
            "C1",
            Box::new(doctor("probe", any, |s| {
                for l in s["layers"].as_array_mut().unwrap() {
                    l["val_acc"] = json!(0.26);
                }
            })),
        ),
        // C2: the mid-depth controller no better than none, the last layer best.
        (
            "C2",
            Box::new(doctor("control", any, |s| {
                s["layers"][1]["post"] = rollout(500.0, 0.0, 0.01);
                s["layers"][2]["post"] = rollout(500.0, 0.0, 0.4);
            })),
        ),
        // C3: β off the changes, dense and ambiguous at the operating α.
        (
            "C3",
            Box::new(doctor("meta", frozen, |s| {
                s["metrics"]["f1"] = json!(0.3);
                s["metrics"]["switches_per_trajectory"] = json!(9.0);
                s["metrics"]["beta_ambiguous"] = json!(0.4);
            })),
        ),
        // C4: internal RL stays at zero, raw-action RL succeeds; forced and co-trained too.
        (
            "C4",
            Box::new(|job: &Job| {
                let mut s = paper_like(job)?;
                if job.stage == "rl" {
                    let (initial, last) = match RlKind::of(&job.config) {
                        RlKind::Internal(Family::Frozen) => (0.0, 0.0),
                        // Forced switching starts where it ends: C6 still holds.
                        _ => (0.9, 0.9),
                    };
                    s["curve"]["initial"] = json!(initial);
                    s["curve"]["last"] = json!(last);
                }
                Some(s)
            }),
        ),
        // C5: no aligned run anywhere; co-training never collapses.
        (
            "C5",
            Box::new(|job: &Job| {
                let mut s = paper_like(job)?;
                if job.stage == "meta" {
                    s["metrics"]["f1"] = json!(0.5);
                    s["metrics"]["switches_per_trajectory"] = json!(5.0);
                }
                Some(s)
            }),
        ),
        // C6: forced switching starts at zero and then learns.
        (
            "C6",
            Box::new(doctor(
                "rl",
                |c| RlKind::of(c) == RlKind::Internal(Family::Forced),
                |s| {
                    s["curve"]["initial"] = json!(0.0);
                    s["curve"]["last"] = json!(0.6);
                },
            )),
        ),
    ];
    for (id, summary) in cases {
        let dir = tempfile::tempdir().unwrap();
        let checks = check(&store(dir.path(), SWEEP, summary));
        let v = verdicts(&checks, id);
        let measured: Vec<&Verdict> = v.iter().filter(|v| **v != Verdict::NotMeasured).collect();
        assert!(!measured.is_empty(), "{id}: {checks:?}");
        assert!(
            measured.iter().all(|v| **v == Verdict::Fail),
            "{id} should fail in every measured part: {:?}",
            checks.iter().filter(|c| c.id == id).collect::<Vec<_>>()
        );
        // The other claims are untouched, but for the one reading the same runs (C3 and C5
        // share the meta runs, C4 and C6 the forced-switch RL runs).
        let partner = match id {
            "C3" => "C5",
            "C5" => "C3",
            "C4" => "C6",
            "C6" => "C4",
            _ => "",
        };
        for other in ["C1", "C2", "C3", "C4", "C5", "C6"]
            .iter()
            .filter(|o| **o != id && **o != partner)
        {
            assert!(
                verdicts(&checks, other).iter().all(|v| *v != Verdict::Fail),
                "{id}'s doctoring failed {other}"
            );
        }
    }
}

#[test]
fn a_claim_without_its_stage_is_not_measured() {
    let dir = tempfile::tempdir().unwrap();
    let text = "name = \"meta-only\"\npreset = \"ci\"\nstages = [\"meta\"]\nseeds = [0, 1]\n\
                seed_keys = [\"meta.seed\"]\n";
    let checks = check(&store(dir.path(), text, paper_like));
    for id in ["C1", "C2", "C4", "C6"] {
        for c in checks.iter().filter(|c| c.id == id) {
            assert_eq!(c.verdict, Verdict::NotMeasured, "{c:?}");
            assert!(c.measured.contains("has no"), "{c:?}");
        }
    }
    // One α: C5 needs at least two.
    assert!(
        verdicts(&checks, "C5")
            .iter()
            .all(|v| *v == Verdict::NotMeasured)
    );
    assert_eq!(
        verdicts(&checks, "C3")[0],
        Verdict::Fail,
        "α = 0.1 is not aligned here"
    );
}

#[test]
fn degenerate_stores_give_clear_messages() {
    let dir = tempfile::tempdir().unwrap();
    // No store, and a folder that is not one.
    let e = Sweep::open(&dir.path().join("nosuch")).err().unwrap();
    assert!(e.to_string().contains("not a sweep store"), "{e}");
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let e = Sweep::open(&empty).err().unwrap();
    assert!(
        format!("{e:#}").contains("has this sweep been run"),
        "{e:#}"
    );
    // Planned, nothing finished: every check NOT MEASURED, and a report is still written.
    let sweep = store(dir.path(), SWEEP, |_| None);
    let checks = check(&sweep);
    assert!(checks.iter().all(|c| c.verdict == Verdict::NotMeasured));
    assert!(
        checks
            .iter()
            .any(|c| c.measured.contains("no meta job has finished yet"))
    );
    let w = write(&sweep, Spread::Iqr).unwrap();
    assert!(
        std::fs::read_to_string(&w.path)
            .unwrap()
            .contains("| meta | 0 / 18 |")
    );
}

#[test]
fn a_missing_or_null_metric_is_reported_not_a_panic() {
    // serde_json writes NaN as null: a NaN distortion reaches the analysis as a null.
    let dir = tempfile::tempdir().unwrap();
    let sweep = store(
        dir.path(),
        SWEEP,
        doctor(
            "meta",
            |c| Family::of(c) == Family::Frozen,
            |s| {
                s["metrics"]["distortion"] = json!(f64::NAN);
            },
        ),
    );
    assert!(
        sweep
            .summaries
            .values()
            .any(|s| s["metrics"]["distortion"].is_null())
    );
    let checks = check(&sweep);
    let kink = checks
        .iter()
        .find(|c| c.claim.contains("slope discontinuity"))
        .unwrap();
    assert_eq!(kink.verdict, Verdict::NotMeasured, "{kink:?}");
    assert!(
        kink.measured.contains("9 finished meta jobs lack a metric"),
        "{kink:?}"
    );
    write(&sweep, Spread::Iqr).unwrap();
}

#[test]
fn the_report_writes_its_figures_and_refuses_a_hand_written_report() {
    let dir = tempfile::tempdir().unwrap();
    let sweep = store(dir.path(), SWEEP, paper_like);
    let w = write(&sweep, Spread::Sd).unwrap();
    assert!(w.skipped.is_empty(), "{:?}", w.skipped);
    let md = std::fs::read_to_string(&w.path).unwrap();
    for name in [
        "probe-layers",
        "control-layers",
        "rate-distortion",
        "rl-success-post",
    ] {
        assert!(md.contains(&format!("figures/{name}.svg")), "{name}");
        let svg = std::fs::read_to_string(sweep.root.join(format!("figures/{name}.svg"))).unwrap();
        let doc = roxmltree::Document::parse(&svg).unwrap();
        let texts: Vec<&str> = doc.descendants().filter_map(|n| n.text()).collect();
        let expect: &[&str] = match name {
            "rate-distortion" => &[
                "frozen",
                "co-trained",
                "forced switching",
                "subgoal-aligned",
            ],
            "rl-success-post" => &["internal RL (frozen) (n = 3)", "raw-action RL (n = 3)"],
            "probe-layers" => &["probe", "chance"],
            _ => &["takes 0->1", "task success", "uncontrolled"],
        };
        for e in expect {
            assert!(
                texts.iter().any(|t| t.contains(e)),
                "{name} lacks {e}: {texts:?}"
            );
        }
    }
    assert!(md.contains("Largest slope discontinuity"), "{md}");
    // Where the chains break: the k-th choice of the post task made by the episodes able to.
    assert!(
        md.contains("| controlled layer | 0 first | 0->1 | 1->2 | 2->3 | 3->0 | 0->1 |"),
        "{md}"
    );
    assert!(
        md.contains("| none | 1.000 | 0.010 | 0 | – | – | – |"),
        "{md}"
    );
    assert!(md.contains("| 2 | 1.000 | 0.500 | 0 | – | – | – |"), "{md}");
    assert!(sweep.root.join("tables/meta.csv").is_file());
    assert!(sweep.root.join("tables/all.csv").is_file());
    // A REPORT.md not written by tempo is never replaced.
    std::fs::write(&w.path, "# my notes\n").unwrap();
    let e = write(&sweep, Spread::Iqr).err().unwrap();
    assert!(
        e.to_string().contains("not written by `tempo report`"),
        "{e}"
    );
    assert_eq!(std::fs::read_to_string(&w.path).unwrap(), "# my notes\n");
}

#[test]
fn a_swept_layer_gets_a_frontier_per_layer_and_the_claims_read_l_over_2() {
    let dir = tempfile::tempdir().unwrap();
    let text = "name = \"layers\"\npreset = \"ci\"\nstages = [\"meta\"]\nseeds = [0, 1]\n\
                seed_keys = [\"meta.seed\"]\n[grid]\nmeta.layer = [1, 2]\n\
                meta.kl_weight = [0, 0.17, 1]\n";
    let sweep = store(dir.path(), text, |job| {
        let mut s = paper_like(job)?;
        // Layer 1 is never aligned: only L/2 = 2 may count for C3 and C5.
        if job.stage == "meta" && job.config.meta.layer == 1 {
            s["metrics"]["f1"] = json!(0.2);
        }
        Some(s)
    });
    let runs = tempo::analysis::claims::meta_runs(&sweep);
    let groups: Vec<String> = tempo::analysis::claims::frontiers(&runs)
        .iter()
        .map(|(g, f)| {
            assert!(f.is_ok());
            g.name()
        })
        .collect();
    assert_eq!(groups, ["frozen, layer 1", "frozen, layer 2"]);
    let checks = check(&sweep);
    let aligned = checks
        .iter()
        .find(|c| c.claim.starts_with("β is aligned"))
        .unwrap();
    assert_eq!(aligned.verdict, Verdict::Pass, "{aligned:?}");
    assert!(aligned.measured.contains("n = 2"), "{aligned:?}");
}

#[test]
fn a_swept_layer_gets_a_by_layer_table_and_figure_and_c4_reads_l_over_2() {
    let dir = tempfile::tempdir().unwrap();
    let text = "name = \"layers\"\npreset = \"ci\"\nstages = [\"probe\", \"meta\", \"rl\"]\n\
                seeds = [0, 1, 2]\nseed_keys = [\"meta.seed\", \"rl.seed\"]\n[grid]\n\
                meta.kl_weight = [0.1, 0.17]\nmeta.layer = [0, 2, 4]\n[ablations.frozen]\n\
                [ablations.forced]\nmeta.forced_switch = true\n\
                [ablations.raw]\nrl.method = \"raw\"\n";
    // Mid-depth (L/2 = 2) at α = 0.1 is best for alignment and for internal RL. Pooled over
    // layers or over α, C4's median would fail (0.1 and 0.4), and so would C6's start (0).
    let sweep = store(dir.path(), text, |job| {
        let mut s = paper_like(job)?;
        let (l, a) = (job.config.meta.layer, job.config.meta.kl_weight);
        let kind = RlKind::of(&job.config);
        match job.stage.as_str() {
            "meta" if Family::of(&job.config) == Family::Frozen => {
                let f1 = match l {
                    2 if a == 0.1 => 0.99,
                    2 => 0.98,
                    _ => 0.3 + 0.1 * l as f64,
                };
                s["metrics"]["f1"] = json!(f1);
            }
            "rl" if kind == RlKind::Internal(Family::Frozen) => {
                let last = if a == 0.1 {
                    [0.0, 0.8, 0.1][l / 2]
                } else {
                    [0.0, 0.0, 0.1][l / 2]
                };
                s["curve"]["last"] = json!(last);
                s["curve"]["points"][2][1] = json!(last);
                // Graded where success is 0: layer 4's codes steer furthest at α = 0.17.
                let best = match a == 0.1 {
                    true => [0.5, 1.5, 1.0][l / 2],
                    false => [0.5, 1.0, 1.25][l / 2],
                };
                s["code_search"] = json!({"best_subgoals": best});
            }
            "rl" if kind == RlKind::Internal(Family::Forced) && l != 2 => {
                s["curve"]["initial"] = json!(0.0);
                s["curve"]["points"][0][1] = json!(0.0);
            }
            _ => {}
        }
        Some(s)
    });
    let checks = check(&sweep);
    let find = |claim: &str| checks.iter().find(|c| c.claim.starts_with(claim)).unwrap();
    let c4 = find("internal RL solves");
    assert_eq!(c4.verdict, Verdict::Pass, "{c4:?}");
    assert!(c4.measured.contains("n = 3 at layer 2, α = 0.1)"), "{c4:?}");
    let raw = find("raw-action RL does not");
    assert_eq!(raw.verdict, Verdict::Pass, "{raw:?}");
    assert!(raw.measured.contains("(n = 3)"), "{raw:?}");
    let c6 = find("forced switching starts");
    assert_eq!(c6.verdict, Verdict::Pass, "{c6:?}");
    assert!(c6.measured.contains("n = 3 at layer 2, α = 0.1)"), "{c6:?}");
    let w = write(&sweep, Spread::Iqr).unwrap();
    assert!(w.skipped.is_empty(), "{:?}", w.skipped);
    let md = std::fs::read_to_string(&w.path).unwrap();
    assert!(md.contains("## By controlled layer"), "{md}");
    assert!(
        md.contains("| α = 0.1, layer 2 | 0,1,2 | 0.990 [0.990, 0.990] |"),
        "{md}"
    );
    assert!(
        md.contains(
            "Best by median boundary F1: α = 0.1: layer 2 (0.990); α = 0.17: layer 2 (0.980)."
        ),
        "{md}"
    );
    assert!(
        md.contains("Best by median internal-RL success: α = 0.1: layer 2 (0.800)"),
        "{md}"
    );
    assert!(
        md.contains(
            "Best by median subgoals per episode of the best constant code: α = 0.1: layer 2 \
             (1.500); α = 0.17: layer 4 (1.250)."
        ),
        "{md}"
    );
    let csv = std::fs::read_to_string(sweep.root.join("tables/layers.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 6, "{csv}");
    let svg = std::fs::read_to_string(sweep.root.join("figures/layers.svg")).unwrap();
    let doc = roxmltree::Document::parse(&svg).unwrap();
    let texts: Vec<&str> = doc.descendants().filter_map(|n| n.text()).collect();
    for e in [
        "boundary F1 of β",
        "rate: KL",
        "distortion: action NLL",
        "internal RL: final success",
        "code search: subgoals per episode",
        "subgoal probe",
        "α = 0.1",
        "α = 0.17",
        "chance",
    ] {
        assert!(texts.iter().any(|t| t.contains(e)), "layers.svg lacks {e}");
    }
}

#[test]
fn odd_summaries_are_not_measured_rather_than_a_panic_or_a_pass() {
    let dir = tempfile::tempdir().unwrap();
    let sweep = store(dir.path(), SWEEP, |job| {
        let mut s = paper_like(job)?;
        match job.stage.as_str() {
            "probe" => s["layers"] = json!([]),
            "control" => {
                s["layers"][1]["post"]["success_rate"] = Value::Null;
                s.as_object_mut().unwrap().remove("uncontrolled_post");
            }
            // Raw-action RL logged nothing: it must not count as a failed baseline.
            "rl" if RlKind::of(&job.config) == RlKind::Raw => {
                s["curve"]["points"] = json!([]);
            }
            _ => {}
        }
        Some(s)
    });
    let checks = check(&sweep);
    let find = |start: &str| checks.iter().find(|c| c.claim.starts_with(start)).unwrap();
    for c in checks.iter().filter(|c| c.id == "C1" || c.id == "C2") {
        assert_eq!(c.verdict, Verdict::NotMeasured, "{c:?}");
    }
    let raw = find("raw-action RL does not");
    assert_eq!(raw.verdict, Verdict::NotMeasured, "{raw:?}");
    assert!(
        raw.measured.contains("3 finished rl jobs lack a metric"),
        "{raw:?}"
    );
    write(&sweep, Spread::Iqr).unwrap();
}

#[test]
fn controllers_on_a_task_without_an_unseen_transition_say_so() {
    // 0-1-4-5 is labels 0 -> 2, which pretraining shows (Table A1's first task).
    let text = SWEEP.replace(
        "control.layers = [0, 2, 4]",
        "control.layers = [0, 2, 4]\ncontrol.task = \"0-1-4-5\"",
    );
    let dir = tempfile::tempdir().unwrap();
    let sweep = store(dir.path(), &text, paper_like);
    for c in check(&sweep).iter().filter(|c| c.id == "C2") {
        assert_eq!(c.verdict, Verdict::NotMeasured, "{c:?}");
        assert!(
            c.measured
                .contains("control.task = 0-1-4-5 has no subgoal transition"),
            "{c:?}"
        );
    }
    // The report still shows the controllers' success and where the episodes break off.
    let w = write(&sweep, Spread::Iqr).unwrap();
    let md = std::fs::read_to_string(&w.path).unwrap();
    assert!(
        md.contains("no transition that pretraining never shows.\n\n| layer | success |"),
        "{md}"
    );
    assert!(md.contains("| 2 | 0.250 |"), "{md}");
    assert!(md.contains("| controlled layer | 0 first | 0->2 |"), "{md}");
}

#[test]
fn c2_reads_the_controllers_of_the_task_with_an_unseen_transition_only() {
    // sweeps/cpu-ctrl-layers.toml's shape: controllers on the post task and, in another
    // condition, on seen subgoals (0-1-4-5: labels 0 -> 2), where they succeed more often and
    // never take 0->1. Pooled, the seen task's jobs would halve L/2's 0->1 rate and lift its
    // success.
    let text = control_sweep(
        r#"[ablations.seen]
control.layers = [2]
control.task = "0-1-4-5"
[ablations.post]
control.layers = [0, 2, 4]
"#,
    );
    let dir = tempfile::tempdir().unwrap();
    let sweep = store(dir.path(), &text, |job| {
        (job.stage == "control").then(|| {
            if job.config.control.task == "0-1-4-5" {
                json!({
                    "uncontrolled_post": rollout(500.0, 0.0, 0.0),
                    "layers": [{"layer": 2, "post": {
                        "episodes": 500.0, "success_rate": 0.9,
                        "transitions": {"0->2": [500.0, 450.0]},
                    }}],
                })
            } else {
                paper_like(job).unwrap()
            }
        })
    });
    let checks = check(&sweep);
    let c2: Vec<_> = checks.iter().filter(|c| c.id == "C2").collect();
    assert_eq!(c2.len(), 2);
    for c in &c2 {
        assert_eq!(c.verdict, Verdict::Pass, "{c:?}");
        assert!(
            c.measured
                .contains("layer 2: 0.500 take 0->1 (post success 0.250)"),
            "{c:?}"
        );
    }
}

#[test]
fn c2_pools_the_post_task_with_its_colours_written_out() {
    // `post` and its colours are one task: their controllers pool (median of 0.5, 0.5, 0.7, 0.7).
    let text = control_sweep(
        r#"[ablations.post]
control.layers = [0, 2, 4]
[ablations.spelled]
control.layers = [0, 2, 4]
control.task = "0-1-2-3-4-5-6-7-0-1-2-3"
"#,
    );
    let dir = tempfile::tempdir().unwrap();
    let sweep = store(dir.path(), &text, |job| {
        (job.stage == "control").then(|| {
            if job.config.control.task == "post" {
                paper_like(job).unwrap()
            } else {
                let layers: Vec<Value> = [(0, 0.2), (2, 0.7), (4, 0.1)]
                    .iter()
                    .map(|(l, r)| json!({"layer": l, "post": rollout(500.0, r / 2.0, *r)}))
                    .collect();
                json!({"uncontrolled_post": rollout(500.0, 0.0, 0.01), "layers": layers})
            }
        })
    });
    let checks = check(&sweep);
    let c2 = checks.iter().find(|c| c.id == "C2").unwrap();
    assert!(
        c2.measured
            .starts_with("layer 2: 0.600 [0.500, 0.700] take 0->1"),
        "{c2:?}"
    );
}

#[test]
fn a_probe_must_beat_the_majority_guess_when_the_labels_are_imbalanced() {
    let dir = tempfile::tempdir().unwrap();
    let sweep = store(dir.path(), SWEEP, |job| {
        let mut s = paper_like(job)?;
        if job.stage == "probe" {
            // Accuracy 0.55 is chance + 0.3 but only majority + 0.05.
            s["majority"] = json!(0.5);
        }
        Some(s)
    });
    let checks = check(&sweep);
    let c = checks.iter().find(|c| c.id == "C1").unwrap();
    assert_eq!(c.verdict, Verdict::Fail, "{c:?}");
}

#[test]
fn controllers_are_reported_per_base_setting() {
    // sweeps/cpu-bases.toml's shape: one set of controllers per base setting and seed.
    let text = control_sweep(
        r#"[ablations.short]
base.steps = 100
[ablations.long]
base.steps = 200
"#,
    );
    let dir = tempfile::tempdir().unwrap();
    let sweep = store(dir.path(), &text, |job| {
        (job.stage == "control").then(|| {
            let r = if job.config.base.steps == 200 {
                0.4
            } else {
                0.1
            };
            json!({
                "uncontrolled_post": rollout(500.0, 0.0, 0.01),
                "layers": [{"layer": 2, "post": rollout(500.0, r / 2.0, r)}],
            })
        })
    });
    let w = write(&sweep, Spread::Iqr).unwrap();
    let md = std::fs::read_to_string(&w.path).unwrap();
    let short = md.find("### ablation=\"short\"").expect(&md);
    let long = md
        .find("### ablation=\"long\"")
        .expect("a section per setting");
    assert!(short < long, "in plan order: {md}");
    assert!(md[short..long].contains("| 2 | 0.100 | 0.050 |"), "{md}");
    assert!(md[long..].contains("| 2 | 0.400 | 0.200 |"), "{md}");
    assert!(
        md[long..].contains("| 2 | 1.000 | 0.400 | 0 | – | – | – |"),
        "{md}"
    );
    for name in ["ablation-short", "ablation-long"] {
        assert!(
            sweep
                .root
                .join(format!("figures/control-layers-{name}.svg"))
                .is_file()
        );
    }
}

#[test]
fn the_beta_traces_figure_shows_the_best_run_that_kept_its_traces() {
    use tempo::stages::meta::traces::{Trace, write_traces};
    let dir = tempfile::tempdir().unwrap();
    let sweep = store(dir.path(), SWEEP, paper_like);
    // Frozen-base metacontrollers at α = 0.17 (F1 0.99, every seed) and α = 0 (F1 0.3).
    let frozen_meta = |alpha: f64, seed: u64| {
        let (job, _) = sweep
            .finished("meta")
            .into_iter()
            .find(|(j, _)| {
                Family::of(&j.config) == Family::Frozen
                    && j.config.meta.kl_weight == alpha
                    && j.config.meta.seed == seed
            })
            .unwrap();
        sweep.job_dir(&job.id).join("traces.mcap")
    };
    let trace = Trace {
        index: 0,
        beta: vec![1.0, 0.0, 0.9, 0.0],
        z: vec![vec![0.0]; 4],
        actions: vec![0; 4],
        subgoals: vec![0, 0, 1, 1],
        switches: vec![true, false, true, false],
    };
    let (best, other) = (frozen_meta(0.17, 1), frozen_meta(0.0, 0));
    for path in [&best, &other] {
        write_traces(path, std::slice::from_ref(&trace)).unwrap();
    }
    let caption = |sweep: &Sweep| {
        let md = std::fs::read_to_string(write(sweep, Spread::Iqr).unwrap().path).unwrap();
        md.lines()
            .find(|l| l.starts_with("*β of the frozen-base"))
            .map(str::to_string)
    };
    // Seeds 0 and 2 tie with seed 1 but, like records cloned from git, keep no traces.
    let shown = caption(&sweep).expect("a β figure");
    assert!(shown.contains("α = 0.17, seed 1 (F1 0.990)"), "{shown}");
    assert!(sweep.root.join("figures/beta-traces.svg").is_file());
    std::fs::remove_file(&best).unwrap();
    let shown = caption(&sweep).expect("a β figure");
    assert!(shown.contains("α = 0, seed 0 (F1 0.300)"), "{shown}");
    std::fs::remove_file(&other).unwrap();
    assert_eq!(caption(&sweep), None, "no run kept its traces");
}
