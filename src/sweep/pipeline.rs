//! The pipeline's stages as sweep [`Stage`]s: thin adapters from the stage functions of the
//! other modules (data → base → {probe, control} → meta | compile → rl) to the sweep framework.
//! Each adapter names the config sections its stage reads, which is what its job hash covers.

use super::stage::{JobContext, Metrics, Stage};
use crate::config::Config;
use anyhow::Result;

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
        let mut t = toml::Table::new();
        t.insert(
            "env".into(),
            config.get("env").expect("every config has env"),
        );
        t.insert(
            "data".into(),
            config.get("data").expect("every config has data"),
        );
        toml::Value::Table(t)
    }

    fn run(&self, ctx: &JobContext) -> Result<Metrics> {
        let summary = crate::data::run_stage(ctx.config, ctx.dir)?;
        ctx.log(format!("{}\n{}", summary.d, summary.d_star));
        match serde_json::to_value(&summary)? {
            serde_json::Value::Object(m) => Ok(m),
            other => anyhow::bail!("data summary is not an object: {other}"),
        }
    }
}
