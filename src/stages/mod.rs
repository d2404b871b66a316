//! The pipeline: its stages, in order, and the [`Config`] they make up.
//!
//! data → base → {probe, control} → meta | compile → rl (docs/architecture.md). Each stage is one module that
//! owns its config section (declared with [`section!`](crate::section), with its values per
//! preset and its checks), its run function and its [`Stage`] impl. The [`pipeline!`] list below
//! is the registry: one line per section, naming its stage, generates the `Config` struct, its
//! presets and validation, and [`Registry::standard`] — the sweep framework, the Slurm worker
//! and the command line (`tempo STAGE … --out DIR`) all find stages there and nowhere else.
//! Adding a stage is one new module and one line here (docs/adding-a-stage.md).

pub mod base;
pub mod compile;
pub mod control;
pub mod data;
pub mod meta;
pub mod probe;
pub mod rl;

use crate::config::{self, ConfigError, Preset, Section};
use crate::env::{EnvConfig, EnvKind, ObsEncoding};
use crate::job::JobContext;
use crate::seed::Stream;
use anyhow::Result;
use serde::Serialize;
use std::borrow::Cow;

/// A job's headline numbers: written to its `summary.json`; the scalar entries go into a sweep's
/// run index.
pub type Metrics = serde_json::Map<String, serde_json::Value>;

/// One pipeline stage, run as many jobs (one per distinct config section and upstream).
pub trait Stage: Send + Sync {
    /// The stage's name: its CLI subcommand, config section and job-id prefix (`base`).
    fn name(&self) -> &'static str;

    /// One line for `tempo --help`.
    fn about(&self) -> &'static str;

    /// Every stage whose output this one may read (each becomes a `--NAME DIR` flag).
    fn inputs(&self) -> &'static [&'static str];

    /// The stages whose finished outputs this configuration reads (e.g. a co-trained
    /// metacontroller needs no base); by default all of [`Stage::inputs`].
    fn upstream(&self, _config: &Config) -> Vec<&'static str> {
        self.inputs().to_vec()
    }

    /// The part of the configuration the stage's output depends on. The job hash covers exactly
    /// this value (plus upstream hashes), so it must include every key `run` reads and no other:
    /// a key left out is a stale cache, a key put in is a needless re-run. A section hashed by an
    /// upstream job (`env`, by `data`) is inherited and not repeated. By default, the stage's own
    /// section.
    fn section(&self, config: &Config) -> toml::Value {
        sections(config, &[self.name()])
    }

    /// The config sections [`Stage::section`], [`Stage::upstream`] and [`Stage::check`] read
    /// (besides what upstream jobs read): a sweep's planner hashes a job only for a combination
    /// of these sections' values it has not seen, so a section missing here would merge jobs
    /// that differ (the planner refuses a stage whose section names one it leaves out). By
    /// default, the stage's own section.
    fn reads(&self, _config: &Config) -> Vec<&'static str> {
        vec![self.name()]
    }

    /// Version of what the stage writes; bump it when outputs change meaning so stored jobs
    /// made by older code are not reused.
    fn version(&self) -> u32 {
        1
    }

    /// Files every finished run of the stage holds besides `summary.json` (what `--NAME DIR`
    /// must contain).
    fn outputs(&self) -> &'static [&'static str] {
        &[]
    }

    /// The random streams the stage draws from (each a stage-and-purpose name).
    fn streams(&self) -> &'static [Stream] {
        &[]
    }

    /// Constraints between the stage's section and others (e.g. a layer the base model has),
    /// checked with every validation of the configuration.
    fn check(&self, _config: &Config) -> Result<(), ConfigError> {
        Ok(())
    }

    /// A lower estimate of the job's peak memory, for refusing an absurd size (a batch of 10⁸)
    /// before it allocates ([`Memory`]); `None`: the stage gives none.
    fn memory(&self, _config: &Config) -> Option<Memory> {
        None
    }

    /// Produces the job's artifacts under [`JobContext::dir`] and returns its metrics (the caller
    /// writes them as `summary.json`). In a sweep, errors and panics are caught and recorded;
    /// they never stop the sweep.
    fn run(&self, config: &Config, job: &JobContext) -> Result<Metrics>;
}

/// Declares the configuration's sections, in pipeline order, and the stage of each (the
/// environment's section has none: `data` hashes it).
macro_rules! pipeline {
    ($(
        $(#[doc = $doc:literal])*
        $name:ident: $section:ty $(=> $stage:expr)?;
    )*) => {
        /// Everything a run needs: the environment and one section per stage. A run is
        /// reproducible from this value and the code version alone.
        #[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        pub struct Config {
            $( $(#[doc = $doc])* pub $name: $section, )*
        }

        impl Config {
            /// The configuration of a built-in preset.
            pub fn preset(preset: Preset) -> Config {
                Config { $( $name: <$section as Section>::preset(preset), )* }
            }

            /// Every section's name and key table, in order.
            pub fn sections() -> Vec<(&'static str, &'static [config::Key])> {
                vec![$( (stringify!($name), <$section as config::Keys>::KEYS), )*]
            }

            /// Checks every range and constraint; the error names the offending key.
            pub fn validate(&self) -> Result<(), ConfigError> {
                self.check_sections(|_| true)?;
                self.check_stages(|_| true)
            }

            /// Checks the ranges and own constraints of the sections `which` names.
            pub fn check_sections(&self, which: impl Fn(&str) -> bool) -> Result<(), ConfigError> {
                $( if which(stringify!($name)) {
                    config::check_section(stringify!($name), &self.$name)?;
                } )*
                Ok(())
            }

            /// Checks the own constraints ([`config::Section::check`], not the ranges) of the
            /// sections `which` names.
            pub fn check_rules(&self, which: impl Fn(&str) -> bool) -> Result<(), ConfigError> {
                $( if which(stringify!($name)) {
                    config::Section::check(&self.$name).map_err(|e| e.in_section(stringify!($name)))?;
                } )*
                Ok(())
            }

            /// Checks the constraints between sections of the pipeline stages `which` names
            /// ([`Stage::check`]).
            pub fn check_stages(&self, which: impl Fn(&str) -> bool) -> Result<(), ConfigError> {
                $( $( if which(stringify!($name)) { Stage::check(&$stage, self)?; } )? )*
                Ok(())
            }

            /// One section, to read a key.
            fn section_ref(&self, name: &str) -> Option<&dyn config::Fields> {
                match name {
                    $( stringify!($name) => Some(&self.$name), )*
                    _ => None,
                }
            }

            /// One section, to set a key.
            fn section_mut(&mut self, name: &str) -> Option<&mut dyn config::Fields> {
                match name {
                    $( stringify!($name) => Some(&mut self.$name), )*
                    _ => None,
                }
            }
        }

        impl Registry {
            /// The pipeline's stages, in order.
            pub fn standard() -> Registry {
                Registry::new(vec![$( $( Box::new($stage) as Box<dyn Stage>, )? )*])
            }
        }
    };
}

pipeline! {
    /// The environment's rules.
    env: crate::env::EnvConfig;
    /// Expert demonstrations D and D*.
    data: data::DataConfig => data::DataStage;
    /// The pretrained autoregressive model.
    base: base::BaseConfig => base::BaseStage;
    /// Linear probes of the subgoal per layer.
    probe: probe::ProbeConfig => probe::ProbeStage;
    /// Supervised per-subgoal controllers.
    control: control::ControlConfig => control::ControlStage;
    /// The metacontroller.
    meta: meta::MetaConfig => meta::MetaStage;
    /// The CompILE baseline.
    compile: compile::CompileConfig => compile::CompileStage;
    /// RL on the post-training task.
    rl: rl::RlConfig => rl::RlStage;
}

impl Config {
    /// A built-in preset for environment `env`. The grid's presets are [`Config::preset`]; the
    /// ant's replace the `env` section by [`EnvConfig::ant`], take `base.obs = paper` (the ant has
    /// no map to centre), read `data.epsilon` as its expert's control noise (0.1: D is the
    /// noisy set, D* the clean one) and size its datasets for the ant's slower steps
    /// (docs/presets.md).
    pub fn preset_for(preset: Preset, env: EnvKind) -> Config {
        let mut config = Config::preset(preset);
        if env == EnvKind::Ant {
            config.env = EnvConfig::ant();
            config.base.obs = ObsEncoding::Paper;
            config.data.epsilon = 0.1;
            let (d, dstar) = match preset {
                Preset::Paper => (
                    config.data.episodes_per_task,
                    config.data.star_episodes_per_task,
                ),
                Preset::Cpu => (200, 100),
                Preset::Ci => (32, 16),
            };
            config.data.episodes_per_task = d;
            config.data.star_episodes_per_task = dstar;
        }
        config
    }

    /// A preset with `key=value` overrides applied in order, validated.
    pub fn resolve(
        preset: Preset,
        env: EnvKind,
        overrides: &[String],
    ) -> Result<Config, ConfigError> {
        let mut config = Config::preset_for(preset, env);
        for spec in overrides {
            let (key, value) = spec
                .split_once('=')
                .ok_or_else(|| ConfigError::Syntax(spec.clone()))?;
            config.set(key.trim(), value.trim())?;
        }
        config.validate()?;
        Ok(config)
    }

    /// Sets one dotted key from its command-line text, read as a TOML value (`6`, `0.5`,
    /// `true`, `"paper"`; bare words that are not TOML are strings).
    pub fn set(&mut self, key: &str, text: &str) -> Result<(), ConfigError> {
        self.set_value(key, config::parse_value(text))
    }

    /// Sets one dotted key to a TOML value, checking that the key exists and the type fits.
    /// Ranges are checked by [`Config::validate`], once all overrides are in.
    pub fn set_value(&mut self, key: &str, value: toml::Value) -> Result<(), ConfigError> {
        // A `section.key` leaf is set in place; anything else (a misspelt key, a whole section)
        // goes through the TOML tree, whose errors list the keys there are.
        if let Some((name, leaf)) = key.split_once('.')
            && let Some(section) = self.section_mut(name)
            && let Some(old) = section.field(leaf)
            && !old.is_table()
        {
            let new = config::coerce(key, &old, value)?;
            return section
                .set_field(leaf, new)
                .map_err(|m| ConfigError::invalid(key, m));
        }
        config::set_value(self, key, value)
    }

    /// The value at a dotted key (a section or a leaf), as TOML.
    pub fn get(&self, key: &str) -> Result<toml::Value, ConfigError> {
        let found = match key.split_once('.') {
            None => self.section_ref(key).map(|s| s.to_value()),
            Some((name, leaf)) => self.section_ref(name).and_then(|s| s.field(leaf)),
        };
        match found {
            Some(v) => Ok(v),
            None => config::get(self, key),
        }
    }

    /// Every leaf key of the configuration, dotted, in declaration order.
    pub fn keys(&self) -> Vec<String> {
        config::leaf_keys(self)
    }

    /// The doc line and range of a dotted leaf key.
    pub fn key_doc(key: &str) -> Option<config::Key> {
        let (section, name) = key.split_once('.')?;
        Config::sections()
            .into_iter()
            .find(|(s, _)| *s == section)?
            .1
            .iter()
            .find(|k| k.name == name)
            .copied()
    }

    /// A configuration stored by a job (`config.toml`, a dataset's metadata). A section the text
    /// lacks is one the job does not read (a dataset keeps only `env` and `data`) or belongs to a
    /// stage added after the job was made: it is taken from `current`. Inside a section, a
    /// missing key declared `#[since = …]` takes that value; any other is an error.
    pub fn from_stored(text: &str, current: &Config) -> Result<Config, toml::de::Error> {
        let mut table: toml::Table = toml::from_str(text)?;
        for (name, _) in Config::sections() {
            if !table.contains_key(name) {
                let section = current.get(name).expect("every section has a value");
                table.insert(name.into(), section);
            }
        }
        toml::Value::Table(table).try_into()
    }

    /// The whole configuration as TOML text.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a Config always serialises")
    }

    /// Sections (`{name: {key: value}}`) without the keys that sit at their
    /// [`since`](config::Key::since) value: a job hashes (and a dataset describes itself) as
    /// before such a key existed, so stores made then keep their jobs. Borrowed when no key is
    /// left out.
    pub fn without_since_values(sections: &toml::Value) -> Cow<'_, toml::Value> {
        let table = |name: &str| sections.get(name).and_then(toml::Value::as_table);
        let all = Config::sections();
        if !all
            .iter()
            .any(|(name, keys)| table(name).is_some_and(|t| keys.iter().any(|k| k.at_since(t))))
        {
            return Cow::Borrowed(sections);
        }
        let mut out = sections.clone();
        for (name, keys) in all {
            if let Some(table) = out.get_mut(name).and_then(toml::Value::as_table_mut) {
                config::remove_since_values(table, keys);
            }
        }
        Cow::Owned(out)
    }
}

impl std::fmt::Display for Config {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.to_toml())
    }
}

/// The stages a sweep or the command line can run, by name, in pipeline order.
pub struct Registry {
    stages: Vec<Box<dyn Stage>>,
}

impl Registry {
    /// A registry of the given stages (the sweep framework's self-test and benches build their
    /// own).
    pub fn new(stages: Vec<Box<dyn Stage>>) -> Registry {
        Registry { stages }
    }

    /// The stage of that name.
    pub fn get(&self, name: &str) -> Option<&dyn Stage> {
        self.stages
            .iter()
            .find(|s| s.name() == name)
            .map(|b| b.as_ref())
    }

    /// Every stage, in pipeline order.
    pub fn stages(&self) -> impl Iterator<Item = &dyn Stage> {
        self.stages.iter().map(|b| b.as_ref())
    }

    /// Every stage name, in pipeline order.
    pub fn names(&self) -> Vec<&'static str> {
        self.stages.iter().map(|s| s.name()).collect()
    }
}

/// The single task of a task key such as `rl.task` (`post`, or colours such as `0-1-4-5`), or an
/// error naming the key.
pub fn one_task(
    rules: &dyn crate::env::Rules,
    key: &str,
    spec: &str,
) -> Result<crate::env::Task, ConfigError> {
    let mut tasks = rules
        .tasks(spec)
        .map_err(|e| ConfigError::invalid(key, e))?;
    if tasks.len() != 1 {
        return Err(ConfigError::invalid(
            key,
            format!("one task at a time, got {} in `{spec}`", tasks.len()),
        ));
    }
    Ok(tasks.remove(0))
}

/// An error naming `key` unless residual layer `layer` exists in the configured base model
/// (0 = the embedding … L = after the last block).
pub fn layer_exists(key: &str, layer: usize, config: &Config) -> Result<(), ConfigError> {
    let depth = config.base.layers;
    if layer > depth {
        return Err(ConfigError::invalid(
            key,
            format!("layer {layer} does not exist: the base has layers 0..={depth}"),
        ));
    }
    Ok(())
}

/// The named sections of a config as one table (what a stage's job hash covers).
pub fn sections(config: &Config, names: &[&str]) -> toml::Value {
    let mut t = toml::Table::new();
    for &name in names {
        let section = config
            .get(name)
            .unwrap_or_else(|e| panic!("stage section `{name}`: {e}"));
        t.insert(name.into(), section);
    }
    toml::Value::Table(t)
}

/// Writes a job's metrics as `dir/summary.json` (atomically): the file that marks a stage
/// command's folder as finished and that a sweep's index reads.
pub fn write_summary(dir: &std::path::Path, metrics: &Metrics) -> Result<()> {
    crate::fsio::write_atomic(
        &dir.join(SUMMARY),
        serde_json::to_string_pretty(metrics)?.as_bytes(),
    )
}

/// The name of a finished job's metrics file.
pub const SUMMARY: &str = "summary.json";

/// A stage's report as metrics: its JSON object. It goes through JSON text so that an `f32` keeps
/// its shortest spelling (`0.50214595`, not the `f64` widening `0.5021459460258484`).
pub fn metrics(report: &impl Serialize) -> Result<Metrics> {
    match serde_json::from_str(&serde_json::to_string(report)?)? {
        serde_json::Value::Object(m) => Ok(m),
        other => anyhow::bail!("stage report is not a JSON object: {other}"),
    }
}

/// A job's estimated peak memory and what it is made of (for the error that refuses it).
#[derive(Clone, Debug, PartialEq)]
pub struct Memory {
    /// Bytes, a lower estimate.
    pub bytes: f64,
    /// How it was computed, naming the keys (`base.batch 64 × 101 steps × …`).
    pub what: String,
}

impl Memory {
    /// What training a transformer on `batch` trajectories keeps for the
    /// backward pass: per token and block the residual, the normalised input, q, k, v, the
    /// attention output and projection, the MLP's two hidden activations (8·width + 2·mlp
    /// floats) and one row of attention probabilities per head (heads·steps), plus the
    /// parameters with their gradients and AdamW moments. It leaves out every temporary, so the
    /// real peak is higher.
    /// Episodes are at most `env.max_steps` + 1 steps long; the model is `config.base`'s.
    pub fn transformer(batch_key: &str, batch: usize, config: &Config) -> Memory {
        let (base, steps) = (&config.base, config.env.max_steps + 1);
        let (l, d, m, h) = (
            base.layers as f64,
            base.width as f64,
            base.mlp as f64,
            base.heads as f64,
        );
        let tokens = batch as f64 * steps as f64;
        let activations = 4.0 * tokens * l * (8.0 * d + 2.0 * m + h * steps as f64);
        let parameters = 16.0 * l * (4.0 * d * d + 2.0 * d * m);
        Memory {
            bytes: activations + parameters,
            what: format!(
                "{batch_key} {batch} × {steps} steps × {} blocks of width {} (mlp {}, {} heads)",
                base.layers, base.width, base.mlp, base.heads
            ),
        }
    }
}
