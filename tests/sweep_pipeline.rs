//! Planning the real pipeline (data → base → {probe, control} → meta): which jobs runs share,
//! and which config changes reach which job hashes.

use std::path::Path;
use tempo::sweep::plan::plan;
use tempo::sweep::{Plan, Registry, SweepSpec};

fn planned(text: &str) -> Plan {
    let spec = SweepSpec::parse(Path::new("p.toml"), text.to_string()).unwrap();
    plan(&spec, &Registry::standard(), &[]).unwrap()
}

fn count(p: &Plan, stage: &str) -> usize {
    p.jobs.iter().filter(|j| j.stage == stage).count()
}

#[test]
fn a_kl_sweep_trains_one_base_and_one_metacontroller_per_value() {
    let p = planned(
        "preset = \"ci\"\nstages = [\"meta\", \"probe\"]\n\
         [grid]\nmeta.kl_weight = [0, 0.05, 0.1, 0.17, 0.3, 0.5, 1]\nmeta.base = [\"frozen\", \"cotrain\"]\n",
    );
    assert_eq!(p.runs.len(), 14);
    assert_eq!(count(&p, "data"), 1);
    assert_eq!(
        count(&p, "base"),
        1,
        "every frozen metacontroller shares one base"
    );
    assert_eq!(count(&p, "probe"), 1, "the probe does not read meta.*");
    assert_eq!(count(&p, "meta"), 14);
    let base = &p.jobs.iter().find(|j| j.stage == "base").unwrap().id;
    for run in &p.runs {
        let meta = p.jobs.iter().find(|j| j.id == run.jobs["meta"]).unwrap();
        let frozen = run.config.meta.base == tempo::config::BaseMode::Frozen;
        assert_eq!(
            meta.upstream.get("base") == Some(base),
            frozen,
            "{:?}",
            run.labels
        );
        assert_eq!(meta.level, if frozen { 2 } else { 1 });
    }
}

#[test]
fn downstream_changes_leave_upstream_hashes_alone() {
    let ids = |set: &str| {
        let p = planned(&format!(
            "preset = \"ci\"\nstages = [\"meta\", \"control\"]\n[set]\n{set}\n"
        ));
        p.runs[0].jobs.clone()
    };
    let a = ids("meta.kl_weight = 0.1");
    let b = ids("meta.kl_weight = 0.3");
    for stage in ["data", "base", "control"] {
        assert_eq!(a[stage], b[stage], "{stage} does not read meta.kl_weight");
    }
    assert_ne!(a["meta"], b["meta"]);
    // A base change reaches base, and through it everything downstream, but not data.
    let c = ids(&format!("meta.kl_weight = 0.1\nbase.seed = {}", 99));
    assert_eq!(a["data"], c["data"]);
    for stage in ["base", "control", "meta"] {
        assert_ne!(a[stage], c[stage], "{stage} is downstream of base");
    }
    // A data change reaches every stage.
    let d = ids("meta.kl_weight = 0.1\ndata.epsilon = 0.2");
    for stage in ["data", "base", "control", "meta"] {
        assert_ne!(a[stage], d[stage], "{stage} is downstream of data");
    }
}
