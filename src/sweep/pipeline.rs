//! The pipeline's stages as sweep [`Stage`]s: thin adapters from the stage functions of the
//! other modules (data → base → {probe, control} → meta | compile → rl) to the sweep framework.
//!
//! Each adapter names the upstream stages it reads and the config sections its output depends
//! on, which is what its job hash covers. A section already covered by an upstream job's hash is
//! not repeated: `env` is hashed by `data`, so every stage downstream of `data` inherits it.

use super::stage::{JobContext, Metrics, Stage};
use crate::config::{BaseMode, Config};
use anyhow::Result;
use serde::Serialize;

/// The stages, in pipeline order.
pub fn stages() -> Vec<Box<dyn Stage>> {
    vec![
        Box::new(DataStage),
        Box::new(BaseStage),
        Box::new(ProbeStage),
        Box::new(ControlStage),
        Box::new(MetaStage),
    ]
}

/// The named sections of a config as one table.
fn sections(config: &Config, names: &[&str]) -> toml::Value {
    let mut t = toml::Table::new();
    for &name in names {
        let section = config
            .get(name)
            .unwrap_or_else(|e| panic!("stage section `{name}`: {e}"));
        t.insert(name.into(), section);
    }
    toml::Value::Table(t)
}

/// A stage report as metrics: its JSON object.
fn metrics(report: &impl Serialize) -> Result<Metrics> {
    match serde_json::to_value(report)? {
        serde_json::Value::Object(m) => Ok(m),
        other => anyhow::bail!("stage report is not a JSON object: {other}"),
    }
}

/// `data`: the expert datasets D and D* as MCAP ([`crate::data::run_stage`]).
pub struct DataStage;

impl Stage for DataStage {
    fn name(&self) -> &'static str {
        "data"
    }

    fn upstream(&self, _config: &Config) -> Vec<&'static str> {
        vec![]
    }

    /// The datasets depend on the environment's rules and the data settings, nothing else.
    fn section(&self, config: &Config) -> toml::Value {
        sections(config, &["env", "data"])
    }

    fn run(&self, ctx: &JobContext) -> Result<Metrics> {
        let summary = crate::data::run_stage(ctx.config, ctx.dir)?;
        ctx.log(format!("{}\n{}", summary.d, summary.d_star));
        metrics(&summary)
    }
}

/// `base`: the pretrained autoregressive model ([`crate::model::stage::run_stage`]).
pub struct BaseStage;

impl Stage for BaseStage {
    fn name(&self) -> &'static str {
        "base"
    }

    fn upstream(&self, _config: &Config) -> Vec<&'static str> {
        vec!["data"]
    }

    fn section(&self, config: &Config) -> toml::Value {
        sections(config, &["base"])
    }

    fn run(&self, ctx: &JobContext) -> Result<Metrics> {
        let data = ctx.upstream_dir("data")?;
        metrics(&crate::model::stage::run_stage(ctx.config, data, ctx.dir)?)
    }
}

/// `probe`: linear probes of the subgoal per layer ([`crate::probe::run_stage`]).
pub struct ProbeStage;

impl Stage for ProbeStage {
    fn name(&self) -> &'static str {
        "probe"
    }

    fn upstream(&self, _config: &Config) -> Vec<&'static str> {
        vec!["data", "base"]
    }

    fn section(&self, config: &Config) -> toml::Value {
        sections(config, &["probe"])
    }

    fn run(&self, ctx: &JobContext) -> Result<Metrics> {
        let (base, data) = (ctx.upstream_dir("base")?, ctx.upstream_dir("data")?);
        metrics(&crate::probe::run_stage(ctx.config, base, data, ctx.dir)?)
    }
}

/// `control`: supervised per-subgoal controllers ([`crate::probe::control::run_stage`]).
pub struct ControlStage;

impl Stage for ControlStage {
    fn name(&self) -> &'static str {
        "control"
    }

    fn upstream(&self, _config: &Config) -> Vec<&'static str> {
        vec!["data", "base"]
    }

    fn section(&self, config: &Config) -> toml::Value {
        sections(config, &["control"])
    }

    fn run(&self, ctx: &JobContext) -> Result<Metrics> {
        let (base, data) = (ctx.upstream_dir("base")?, ctx.upstream_dir("data")?);
        metrics(&crate::probe::control::run_stage(
            ctx.config, base, data, ctx.dir,
        )?)
    }
}

/// `meta`: the metacontroller ([`crate::meta::stage::run_stage`]). On a frozen base it reads the
/// `base` job; co-training starts from a fresh base (App. C.4.2), so it needs no base job, but
/// its hash then covers the base architecture itself.
pub struct MetaStage;

impl Stage for MetaStage {
    fn name(&self) -> &'static str {
        "meta"
    }

    fn upstream(&self, config: &Config) -> Vec<&'static str> {
        match config.meta.base {
            BaseMode::Frozen => vec!["data", "base"],
            BaseMode::Cotrain => vec!["data"],
        }
    }

    fn section(&self, config: &Config) -> toml::Value {
        match config.meta.base {
            BaseMode::Frozen => sections(config, &["meta"]),
            BaseMode::Cotrain => sections(config, &["meta", "base"]),
        }
    }

    fn run(&self, ctx: &JobContext) -> Result<Metrics> {
        let data = ctx.upstream_dir("data")?;
        // Co-training never reads the base folder; any path will do.
        let base = match ctx.config.meta.base {
            BaseMode::Frozen => ctx.upstream_dir("base")?,
            BaseMode::Cotrain => ctx.dir,
        };
        metrics(&crate::meta::stage::run_stage(
            ctx.config, base, data, ctx.dir,
        )?)
    }
}
