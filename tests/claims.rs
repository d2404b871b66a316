//! The CI regression of the paper's claims: `sweeps/ci.toml` run from scratch by the real
//! binary (2,047 s on 2 cores in a clean-clone CI run on 2026-12-21), then every claim that
//! holds at the `ci` preset must PASS (docs/analysis.md, "The claims"). The others are measured
//! and printed but not asserted: at this scale internal RL does not solve the 12-colour task
//! (C4, C6's start; the cpu preset says the same, results/rl-cpu/REPORT.md), β is not
//! quasi-binary, the mid-depth controller completes the first unseen transition only ≈ 3× as
//! often as the uncontrolled base (C2), and co-training is measured at one α only (C5).
//! results/ci/REPORT.md holds the whole table.

use std::process::Command;
use tempo::analysis::claims::{Verdict, check, markdown};
use tempo::analysis::runs::Sweep;

/// The claim parts that hold at the ci preset, by the start of their text (measured: every
/// other part FAILs there, CompILE's is NOT MEASURED).
const HOLD: &[(&str, &str)] = &[
    ("C1", "the subgoal is linearly decodable"),
    ("C1", "decoding is best from mid-depth on"),
    ("C2", "mid-depth control beats control at the last layer"),
    ("C3", "β is aligned with the subgoal switches"),
    ("C3", "β is sparse"),
    ("C4", "raw-action RL does not"),
    ("C4", "internal RL with forced switching"),
    ("C4", "internal RL on a co-trained metacontroller does not"),
    (
        "C5",
        "frozen base: the rate–distortion curve has a subgoal-aligned region",
    ),
    ("C5", "frozen base: the largest slope discontinuity"),
    ("C6", "forced switching does not improve"),
];

#[test]
fn the_ci_sweep_reproduces_the_claims_that_hold_at_its_preset() {
    let results = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tempo"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env("TEMPO_NO_PROGRESS", "1")
        .args(["run", "sweeps/ci.toml", "--results"])
        .arg(results.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "tempo run sweeps/ci.toml failed");
    // The run ends with the claims table and the report.
    assert!(
        stdout.contains("| C1 |") && stdout.contains("report: "),
        "{stdout}"
    );
    let store = results.path().join("ci");
    assert!(store.join("REPORT.md").is_file());

    let sweep = Sweep::open(&store).unwrap();
    let checks = check(&sweep);
    println!("{}", markdown(&checks));
    for (id, start) in HOLD {
        let c = checks
            .iter()
            .find(|c| c.id == *id && c.claim.starts_with(start))
            .unwrap_or_else(|| panic!("no check {id} {start}"));
        assert_eq!(c.verdict, Verdict::Pass, "{c:?}");
    }
    // Every claim is measured: only CompILE (the ci sweep has no compile stage) may be NOT
    // MEASURED.
    for c in &checks {
        assert!(
            c.verdict != Verdict::NotMeasured || c.claim.contains("CompILE"),
            "{c:?}"
        );
    }
    // The base model behind them has learnt the task (docs/paper.md, "Base model").
    let (_, base) = sweep.finished("base")[0];
    let success = base["pretrain"]["success_rate"].as_f64().unwrap();
    let acc = base["train"]["val_acc"].as_f64().unwrap();
    assert!(success >= 0.1, "task-agnostic success {success}");
    assert!(acc > 0.7, "held-out action accuracy {acc}");
}
