//! Typed run configuration: one section per pipeline stage, three presets, and `--set` overrides.
//!
//! A run is fully described by its [`Config`]: the CLI resolves a preset, applies `key=value`
//! overrides (`--set env.grid=6`), and validates the result. The sweep framework uses the same
//! [`Config::set`] path for its axes, so a key means the same thing on the command line and in a
//! sweep file. Stages read only their own section; the section is also what their job hash covers.

mod presets;

use serde::{Deserialize, Serialize};
use std::fmt;

pub use presets::Preset;

pub use crate::env::{EnvConfig, ObsEncoding};

/// Everything a run needs, one section per stage (DESIGN.md, "Stages").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The environment's rules (PAPER.md §1.1).
    pub env: EnvConfig,
    /// Expert demonstrations D and D* (PAPER.md §2).
    pub data: DataConfig,
    /// The pretrained autoregressive model (PAPER.md §3).
    pub base: BaseConfig,
    /// Linear probes of the subgoal per layer (PAPER.md §4.1).
    pub probe: ProbeConfig,
    /// Supervised per-subgoal controllers (PAPER.md §4.2).
    pub control: ControlConfig,
    /// The metacontroller (PAPER.md §5).
    pub meta: MetaConfig,
}

/// Expert datasets D (ε-noisy) and D* (ε = 0).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Which tasks the expert demonstrates: "pretrain" (Table A1), "post", or colour sequences
    /// such as "0-1-2-3,4-5-6-7".
    pub tasks: String,
    /// Episodes per task in D.
    pub episodes_per_task: usize,
    /// Episodes per task in D*.
    pub star_episodes_per_task: usize,
    /// ε of D: probability that the expert's action is replaced by a random non-terminating one.
    pub epsilon: f64,
    /// Seed of all draws (layouts, tie-breaking, ε-actions).
    pub seed: u64,
    /// How many episodes per dataset also get a JSON trace channel for Foxglove.
    pub trace_episodes: usize,
}

/// The base autoregressive model and its training (Eq. 5, Tables A4, A16).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaseConfig {
    /// Observation encoding fed to the model (stored datasets are encoding-free).
    pub obs: ObsEncoding,
    /// Transformer blocks L.
    pub layers: usize,
    /// Residual width n_e.
    pub width: usize,
    /// Attention heads (head dimension = width / heads).
    pub heads: usize,
    /// MLP hidden size (a multiple of `width`).
    pub mlp: usize,
    /// T5 relative-position buckets of the attention bias (0: none).
    pub rel_buckets: usize,
    /// Also learn absolute position embeddings (the paper uses only the relative bias).
    pub abs_pos: bool,
    /// Variance scaling of every initialiser.
    pub init_scale: f64,
    /// Feed the previous action as an input (PAPER.md open question 6).
    pub prev_action: bool,
    /// λ: weight of the next-observation loss (a categorical over the agent's next cell, the
    /// only part of o_{t+1} that changes within an episode).
    pub obs_weight: f64,
    /// Optimiser steps.
    pub steps: usize,
    /// Trajectories per batch.
    pub batch: usize,
    /// AdamW learning rate (constant).
    pub lr: f64,
    /// AdamW decoupled weight decay.
    pub weight_decay: f64,
    /// Gradient clipping by global norm (0: off).
    pub grad_clip: f64,
    /// Fraction of D held out for validation.
    pub val_fraction: f64,
    /// Steps between validation, metrics and checkpoints.
    pub eval_every: usize,
    /// Stop after this many validations without a better validation NLL (0: never stop early).
    pub patience: usize,
    /// Episodes per evaluation rollout.
    pub eval_episodes: usize,
    /// Sample rollout actions greedily (arg max) rather than from the policy.
    pub greedy: bool,
    /// Seed of initialisation, batching and rollouts.
    pub seed: u64,
}

/// Linear probes of the ground-truth subgoal from e_{t,l} (App. C.2, Table A6).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeConfig {
    /// Optimiser steps per layer.
    pub steps: usize,
    /// Time steps per batch.
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Fraction of D* trajectories held out for scoring.
    pub val_fraction: f64,
    pub seed: u64,
}

/// Supervised low-rank controllers, one per subgoal (App. C.3, Table A7).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlConfig {
    /// Rank of each controller U = up · down.
    pub rank: usize,
    /// Controlled layers (after block l; 0 = the embedding). Empty: L/2 only.
    pub layers: Vec<usize>,
    pub steps: usize,
    /// Trajectories per batch.
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Episodes of the post-training task per evaluation.
    pub eval_episodes: usize,
    pub seed: u64,
}

/// Whether the metacontroller trains through a frozen pretrained base or co-trains it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BaseMode {
    /// θ frozen (the paper's method).
    Frozen,
    /// θ and φ trained jointly on Eq. 3 (App. C.4.2): the grid starts θ from scratch.
    Cotrain,
}

/// How the metacontroller's non-causal sequence embedding s(e_{1:T}) is formed (Eq. 13; PAPER.md
/// open question 2: the paper's SSM embedder has an unstated depth and pooling).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Embedder {
    /// The GRU stack's state at the last real step (it has read the whole trajectory).
    Last,
    /// The mean of the GRU stack's outputs over the real steps.
    Mean,
    /// A forward and a backward GRU stack of n_s/2 each; s = both final states.
    Bidirectional,
    /// No sequence embedding: the encoder sees e_t and h_{t−1} only (a causal ablation).
    None,
}

/// The metacontroller and its self-supervised training (Eqs. 3, 11–18, Table A9).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetaConfig {
    /// α: weight of Σ_t KL(N(μ_t, Σ_t) ‖ N(0, I)), not weighted by β (App. E.1).
    pub kl_weight: f64,
    /// KL warm-up w: the KL weight is 0 for the first w steps, then ramps linearly to α over the
    /// next w (0: α from the first step, as in the paper). tempo's own: with a short budget any
    /// α > 0 from the start keeps the codes at the prior (posterior collapse, measured).
    pub kl_warmup: usize,
    /// Controlled layer l (after block l).
    pub layer: usize,
    /// `frozen` or `cotrain`.
    pub base: BaseMode,
    /// β ≡ 1 in training and use (App. C.4.1).
    pub forced_switch: bool,
    /// Gumbel-sigmoid switch (App. C.6, grid rate–distortion sweep): logistic noise on the switch
    /// logit in training; in evaluation β = σ(logit / τ) without noise.
    pub gumbel: bool,
    /// Temperature of the Gumbel-sigmoid.
    pub gumbel_temperature: f64,
    /// n_z: latent code size.
    pub n_z: usize,
    /// Hidden size of the controller encoder MLP.
    pub encoder_hidden: usize,
    /// Hidden size of the decoder hypernetwork.
    pub decoder_hidden: usize,
    /// Hidden size of the switching unit's MLP (not given in the paper).
    pub switch_hidden: usize,
    /// n_h: history GRU size.
    pub n_h: usize,
    /// n_s: sequence embedding size.
    pub n_s: usize,
    /// How s is formed: `last`, `mean`, `bidirectional` or `none`.
    pub embedder: Embedder,
    /// L_emb: stacked GRU layers of the embedder (per direction).
    pub embedder_layers: usize,
    /// λ: weight of the observation NLL −ln p(o_{t+1} | ·) in Eq. 3 (0 in Table A9), whatever
    /// `base.obs_weight` was in pretraining; needs a base with an observation head
    /// (`base.obs_weight` > 0).
    pub obs_weight: f64,
    /// Rank of the controller U = up(z) · down(z).
    pub rank: usize,
    pub steps: usize,
    /// Trajectories per batch.
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Fraction of D* held out for the metrics.
    pub val_fraction: f64,
    /// Switch-boundary matching tolerance in steps (for precision/recall/F1).
    pub tolerance: usize,
    /// Trajectories written as β/z traces.
    pub trace_trajectories: usize,
    pub seed: u64,
}

/// A bad configuration key or value; every variant names the key.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ConfigError {
    #[error("unknown config key `{key}`{}", hint(.known))]
    UnknownKey { key: String, known: Vec<String> },
    #[error("config key `{key}` expects {expected}, got {got} (`{value}`)")]
    WrongType {
        key: String,
        expected: &'static str,
        got: &'static str,
        value: String,
    },
    #[error("config key `{key}`: {message}")]
    Invalid { key: String, message: String },
    #[error("override `{0}` is not of the form key=value (e.g. --set env.grid=6)")]
    Syntax(String),
}

fn hint(known: &[String]) -> String {
    if known.is_empty() {
        String::new()
    } else {
        format!("; keys here are: {}", known.join(", "))
    }
}

impl Config {
    /// The configuration of a built-in preset.
    pub fn preset(preset: Preset) -> Config {
        presets::config(preset)
    }

    /// A preset with `key=value` overrides applied in order, validated.
    pub fn resolve(preset: Preset, overrides: &[String]) -> Result<Config, ConfigError> {
        let mut config = Config::preset(preset);
        for spec in overrides {
            let (key, value) = spec
                .split_once('=')
                .ok_or_else(|| ConfigError::Syntax(spec.clone()))?;
            config.set(key.trim(), value.trim())?;
        }
        config.validate()?;
        Ok(config)
    }

    /// Sets one dotted key from its command-line text. The text is read as a TOML value
    /// (`6`, `0.5`, `true`, `"paper"`); bare words that are not TOML are taken as strings.
    pub fn set(&mut self, key: &str, text: &str) -> Result<(), ConfigError> {
        self.set_value(key, parse_value(text))
    }

    /// Sets one dotted key to a TOML value, checking that the key exists and the type fits.
    /// Ranges are checked by [`Config::validate`], once all overrides are in.
    pub fn set_value(&mut self, key: &str, value: toml::Value) -> Result<(), ConfigError> {
        let mut root = toml::Value::try_from(&*self).expect("a Config always serialises");
        let slot = lookup_mut(&mut root, key)?;
        *slot = coerce(key, slot, value)?;
        *self = root
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Invalid {
                key: key.to_string(),
                message: e.message().to_string(),
            })?;
        Ok(())
    }

    /// The value at a dotted key (a section or a leaf), as TOML.
    pub fn get(&self, key: &str) -> Result<toml::Value, ConfigError> {
        let mut root = toml::Value::try_from(self).expect("a Config always serialises");
        Ok(lookup_mut(&mut root, key)?.clone())
    }

    /// Every leaf key of the configuration, dotted, in declaration order.
    pub fn keys(&self) -> Vec<String> {
        let root = toml::Value::try_from(self).expect("a Config always serialises");
        let mut out = Vec::new();
        collect_keys(&root, "", &mut out);
        out
    }

    /// The whole configuration as TOML text.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a Config always serialises")
    }

    /// Checks ranges and cross-field constraints; the error names the offending key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let e = &self.env;
        let invalid = |key: &str, message: String| ConfigError::Invalid {
            key: key.to_string(),
            message,
        };
        if !(2..=32).contains(&e.grid) {
            return Err(invalid(
                "env.grid",
                format!("must be in 2..=32, got {}", e.grid),
            ));
        }
        if !(1..=64).contains(&e.colours) {
            return Err(invalid(
                "env.colours",
                format!("must be in 1..=64, got {}", e.colours),
            ));
        }
        let cells = e.grid * e.grid;
        if e.colours + e.walls + 1 > cells {
            return Err(invalid(
                "env.walls",
                format!(
                    "{} colours + {} walls + the agent do not fit on a {}×{} grid",
                    e.colours, e.walls, e.grid, e.grid
                ),
            ));
        }
        if e.walls > 64 {
            return Err(invalid(
                "env.walls",
                format!("must be ≤ 64, got {}", e.walls),
            ));
        }
        if !(1..=10_000).contains(&e.max_steps) {
            return Err(invalid(
                "env.max_steps",
                format!("must be in 1..=10000, got {}", e.max_steps),
            ));
        }
        let d = &self.data;
        e.rules()
            .tasks(&d.tasks)
            .map_err(|m| invalid("data.tasks", m))?;
        if !(0.0..1.0).contains(&d.epsilon) {
            return Err(invalid(
                "data.epsilon",
                format!("must be in [0, 1), got {}", d.epsilon),
            ));
        }
        if d.episodes_per_task == 0 {
            return Err(invalid("data.episodes_per_task", "must be ≥ 1".into()));
        }
        if d.star_episodes_per_task == 0 {
            return Err(invalid("data.star_episodes_per_task", "must be ≥ 1".into()));
        }
        let b = &self.base;
        let positive = [
            ("base.layers", b.layers),
            ("base.width", b.width),
            ("base.heads", b.heads),
            ("base.steps", b.steps),
            ("base.batch", b.batch),
            ("base.eval_every", b.eval_every),
            ("probe.steps", self.probe.steps),
            ("probe.batch", self.probe.batch),
            ("control.rank", self.control.rank),
            ("control.steps", self.control.steps),
            ("control.batch", self.control.batch),
            ("meta.n_z", self.meta.n_z),
            ("meta.encoder_hidden", self.meta.encoder_hidden),
            ("meta.decoder_hidden", self.meta.decoder_hidden),
            ("meta.switch_hidden", self.meta.switch_hidden),
            ("meta.n_h", self.meta.n_h),
            ("meta.n_s", self.meta.n_s),
            ("meta.embedder_layers", self.meta.embedder_layers),
            ("meta.rank", self.meta.rank),
            ("meta.steps", self.meta.steps),
            ("meta.batch", self.meta.batch),
        ];
        for (key, v) in positive {
            if v == 0 {
                return Err(invalid(key, "must be ≥ 1".into()));
            }
        }
        if !b.width.is_multiple_of(b.heads) {
            return Err(invalid(
                "base.heads",
                format!("must divide base.width = {}, got {}", b.width, b.heads),
            ));
        }
        if b.mlp == 0 || !b.mlp.is_multiple_of(b.width) {
            return Err(invalid(
                "base.mlp",
                format!(
                    "must be a positive multiple of base.width = {}, got {}",
                    b.width, b.mlp
                ),
            ));
        }
        for (key, v) in [
            ("base.val_fraction", b.val_fraction),
            ("probe.val_fraction", self.probe.val_fraction),
        ] {
            if !(0.0..0.9).contains(&v) {
                return Err(invalid(key, format!("must be in [0, 0.9), got {v}")));
            }
        }
        for (key, v) in [
            ("base.lr", b.lr),
            ("probe.lr", self.probe.lr),
            ("control.lr", self.control.lr),
        ] {
            if !(v > 0.0 && v < 1.0) {
                return Err(invalid(key, format!("must be in (0, 1), got {v}")));
            }
        }
        if self.meta.layer > b.layers {
            return Err(invalid(
                "meta.layer",
                format!(
                    "layer {} does not exist: the base has layers 0..={}",
                    self.meta.layer, b.layers
                ),
            ));
        }
        if !(0.0..=100.0).contains(&self.meta.kl_weight) {
            return Err(invalid(
                "meta.kl_weight",
                format!("must be in [0, 100], got {}", self.meta.kl_weight),
            ));
        }
        if self.meta.gumbel_temperature.is_nan() || self.meta.gumbel_temperature <= 0.0 {
            return Err(invalid("meta.gumbel_temperature", "must be > 0".into()));
        }
        if !(self.meta.val_fraction > 0.0 && self.meta.val_fraction < 0.9) {
            return Err(invalid(
                "meta.val_fraction",
                format!(
                    "must be in (0, 0.9): the metrics need held-out trajectories, got {}",
                    self.meta.val_fraction
                ),
            ));
        }
        if self.meta.embedder == Embedder::Bidirectional && !self.meta.n_s.is_multiple_of(2) {
            return Err(invalid(
                "meta.n_s",
                format!(
                    "must be even with meta.embedder = \"bidirectional\" (n_s/2 per direction), got {}",
                    self.meta.n_s
                ),
            ));
        }
        if !(0.0..=100.0).contains(&self.meta.obs_weight) {
            return Err(invalid(
                "meta.obs_weight",
                format!("must be in [0, 100], got {}", self.meta.obs_weight),
            ));
        }
        if self.meta.obs_weight > 0.0 && b.obs_weight == 0.0 {
            return Err(invalid(
                "meta.obs_weight",
                "needs a base with an observation head: set base.obs_weight > 0 too".into(),
            ));
        }
        if !(self.meta.lr > 0.0 && self.meta.lr < 1.0) {
            return Err(invalid(
                "meta.lr",
                format!("must be in (0, 1), got {}", self.meta.lr),
            ));
        }
        if let Some(&l) = self.control.layers.iter().find(|&&l| l > b.layers) {
            return Err(invalid(
                "control.layers",
                format!(
                    "layer {l} does not exist: the base has layers 0..={}",
                    b.layers
                ),
            ));
        }
        Ok(())
    }
}

impl fmt::Display for Config {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.to_toml())
    }
}

/// Reads command-line text as a TOML value, falling back to a plain string.
fn parse_value(text: &str) -> toml::Value {
    #[derive(Deserialize)]
    struct Probe {
        v: toml::Value,
    }
    match toml::from_str::<Probe>(&format!("v = {text}")) {
        Ok(p) => p.v,
        Err(_) => toml::Value::String(text.to_string()),
    }
}

fn lookup_mut<'a>(
    root: &'a mut toml::Value,
    key: &str,
) -> Result<&'a mut toml::Value, ConfigError> {
    let mut node = root;
    let mut path = String::new();
    for part in key.split('.') {
        let table = match node {
            toml::Value::Table(t) => t,
            _ => {
                return Err(ConfigError::UnknownKey {
                    key: key.to_string(),
                    known: vec![],
                });
            }
        };
        if !table.contains_key(part) {
            let prefix = if path.is_empty() {
                String::new()
            } else {
                format!("{path}.")
            };
            return Err(ConfigError::UnknownKey {
                key: key.to_string(),
                known: table.keys().map(|k| format!("{prefix}{k}")).collect(),
            });
        }
        if !path.is_empty() {
            path.push('.');
        }
        path.push_str(part);
        node = table.get_mut(part).expect("checked above");
    }
    Ok(node)
}

fn type_name(v: &toml::Value) -> &'static str {
    match v {
        toml::Value::String(_) => "a string",
        toml::Value::Integer(_) => "an integer",
        toml::Value::Float(_) => "a number",
        toml::Value::Boolean(_) => "a boolean",
        toml::Value::Datetime(_) => "a date",
        toml::Value::Array(_) => "an array",
        toml::Value::Table(_) => "a table",
    }
}

/// Accepts `new` for the slot currently holding `old` if the types agree (an integer may stand
/// for a number; a whole number may stand for an integer).
fn coerce(key: &str, old: &toml::Value, new: toml::Value) -> Result<toml::Value, ConfigError> {
    use toml::Value as V;
    let wrong = |new: &V| ConfigError::WrongType {
        key: key.to_string(),
        expected: type_name(old),
        got: type_name(new),
        value: new.to_string(),
    };
    match (old, new) {
        (V::Table(_), new) => Err(ConfigError::Invalid {
            key: key.to_string(),
            message: format!("is a section, not a value (cannot set it to `{new}`)"),
        }),
        (V::Float(_), V::Integer(i)) => Ok(V::Float(i as f64)),
        (V::Integer(_), V::Float(f)) if f.fract() == 0.0 && f.abs() < 9e15 => {
            Ok(V::Integer(f as i64))
        }
        (V::Integer(_), V::Integer(i)) if i < 0 => Err(ConfigError::Invalid {
            key: key.to_string(),
            message: format!("must not be negative, got {i}"),
        }),
        (old, new) if std::mem::discriminant(old) == std::mem::discriminant(&new) => Ok(new),
        // A bare word given for a number: report the type clash, not a parse failure.
        (_, new) => Err(wrong(&new)),
    }
}

fn collect_keys(v: &toml::Value, prefix: &str, out: &mut Vec<String>) {
    if let toml::Value::Table(t) = v {
        for (k, child) in t {
            let key = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}.{k}")
            };
            if child.is_table() {
                collect_keys(child, &key, out);
            } else {
                out.push(key);
            }
        }
    } else {
        out.push(prefix.to_string());
    }
}
