//! Typed run configuration, the machinery: the three presets, sections declared with their keys'
//! docs and ranges ([`section!`](crate::section), [`Section`]), `key=value` overrides read as
//! TOML, and errors that name the key.
//!
//! The configuration itself, [`crate::stages::Config`], is the environment's section plus one
//! section per pipeline stage, each declared and given its preset values in the module that owns
//! it (`env`, `stages/data.rs`, …). The CLI resolves a preset, applies `--set` overrides and
//! validates; the sweep framework uses the same [`set_value`] for its axes, so a key means the
//! same thing on the command line and in a sweep file.

pub mod keys;

pub use keys::{Key, Range, remove_since_values};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// A named starting point for a configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The paper's hyperparameters (far too slow for a laptop CPU; documents the paper's scale).
    Paper,
    /// The paper's environment with budgets for a 2-core CPU (the grid reproduction's sweep,
    /// sweeps/cpu.toml, takes about 10 hours there; one run of each stage, minutes to an hour).
    Cpu,
    /// The smallest settings at which the claims are checked: the regression CI runs.
    Ci,
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(Preset::Paper),
            "cpu" => Ok(Preset::Cpu),
            "ci" => Ok(Preset::Ci),
            other => Err(format!(
                "unknown preset `{other}` (expected paper, cpu or ci)"
            )),
        }
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Preset::Paper => "paper",
            Preset::Cpu => "cpu",
            Preset::Ci => "ci",
        })
    }
}

/// Every key of a section with its doc line and range, in order (implemented by
/// [`section!`](crate::section)).
pub trait Keys {
    /// The key table.
    const KEYS: &'static [Key];
}

/// One section's keys read and written one at a time (implemented by
/// [`section!`](crate::section)): a sweep of a million runs sets a few keys per run, which must
/// not cost a round trip of the whole configuration through TOML.
pub trait Fields {
    /// The whole section as TOML.
    fn to_value(&self) -> toml::Value;
    /// One key's value as TOML (`None`: no such key, or no value to show).
    fn field(&self, name: &str) -> Option<toml::Value>;
    /// Sets one key from a TOML value already of its type (see [`set_value`]).
    fn set_field(&mut self, name: &str, value: toml::Value) -> Result<(), String>;
}

/// One section of the configuration (`[env]`, `[base]`, …), declared with
/// [`section!`](crate::section).
pub trait Section: Keys + Fields + Serialize + DeserializeOwned + Clone {
    /// The section's values in a preset (the `paper` values cite the paper's tables).
    fn preset(preset: Preset) -> Self;
    /// Constraints among this section's keys that no single range states (e.g. the heads divide
    /// the width); the error's key is the key within the section.
    fn check(&self) -> Result<(), ConfigError> {
        Ok(())
    }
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

impl ConfigError {
    /// An out-of-range or inconsistent value of `key`.
    pub fn invalid(key: impl Into<String>, message: impl Into<String>) -> ConfigError {
        ConfigError::Invalid {
            key: key.into(),
            message: message.into(),
        }
    }

    /// The same error with its key prefixed by a section name (`steps` → `base.steps`).
    pub fn in_section(self, section: &str) -> ConfigError {
        match self {
            ConfigError::Invalid { key, message } => ConfigError::Invalid {
                key: format!("{section}.{key}"),
                message,
            },
            other => other,
        }
    }

    /// The key the error is about, if any.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::Invalid { key, .. }
            | ConfigError::WrongType { key, .. }
            | ConfigError::UnknownKey { key, .. } => Some(key),
            ConfigError::Syntax(_) => None,
        }
    }
}

fn hint(known: &[String]) -> String {
    if known.is_empty() {
        String::new()
    } else {
        format!("; keys here are: {}", known.join(", "))
    }
}

/// Checks a section's ranges and its own constraints; errors name `name.key`.
pub fn check_section<S: Section>(name: &str, section: &S) -> Result<(), ConfigError> {
    for key in S::KEYS {
        if let (Some(range), Some(value)) = (key.range, section.field(key.name)) {
            range.check(&format!("{name}.{}", key.name), &value)?;
        }
    }
    section.check().map_err(|e| e.in_section(name))
}

/// Reads command-line text as a TOML value (`6`, `0.5`, `true`, `"paper"`), falling back to a
/// plain string for bare words.
pub fn parse_value(text: &str) -> toml::Value {
    #[derive(Deserialize)]
    struct Probe {
        v: toml::Value,
    }
    match toml::from_str::<Probe>(&format!("v = {text}")) {
        Ok(p) => p.v,
        Err(_) => toml::Value::String(text.to_string()),
    }
}

/// Sets one dotted key of `root` to a TOML value, checking that the key exists and the type
/// fits (ranges are checked separately, once all overrides are in).
pub fn set_value<T: Serialize + DeserializeOwned>(
    root: &mut T,
    key: &str,
    value: toml::Value,
) -> Result<(), ConfigError> {
    let mut tree = toml::Value::try_from(&*root).expect("a configuration always serialises");
    let slot = lookup_mut(&mut tree, key)?;
    *slot = coerce(key, slot, value)?;
    *root = tree
        .try_into()
        .map_err(|e: toml::de::Error| ConfigError::invalid(key, e.message()))?;
    Ok(())
}

/// The value at a dotted key of `root` (a section or a leaf), as TOML.
pub fn get<T: Serialize>(root: &T, key: &str) -> Result<toml::Value, ConfigError> {
    let mut tree = toml::Value::try_from(root).expect("a configuration always serialises");
    Ok(lookup_mut(&mut tree, key)?.clone())
}

/// Every leaf key of `root`, dotted, in declaration order.
pub fn leaf_keys<T: Serialize>(root: &T) -> Vec<String> {
    let tree = toml::Value::try_from(root).expect("a configuration always serialises");
    let mut out = Vec::new();
    collect_keys(&tree, "", &mut out);
    out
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
pub(crate) fn coerce(
    key: &str,
    old: &toml::Value,
    new: toml::Value,
) -> Result<toml::Value, ConfigError> {
    use toml::Value as V;
    let wrong = |new: &V| ConfigError::WrongType {
        key: key.to_string(),
        expected: type_name(old),
        got: type_name(new),
        value: new.to_string(),
    };
    match (old, new) {
        (V::Table(_), new) => Err(ConfigError::invalid(
            key,
            format!("is a section, not a value (cannot set it to `{new}`)"),
        )),
        (V::Float(_), V::Integer(i)) => Ok(V::Float(i as f64)),
        (V::Integer(_), V::Float(f)) if f.fract() == 0.0 && f.abs() < 9e15 => {
            Ok(V::Integer(f as i64))
        }
        (V::Integer(_), V::Integer(i)) if i < 0 => Err(ConfigError::invalid(
            key,
            format!("must not be negative, got {i}"),
        )),
        (old, new) if std::mem::discriminant(old) == std::mem::discriminant(&new) => Ok(new),
        // Digits too large for TOML's integers (64-bit signed) parse as a bare word.
        (V::Integer(_), V::String(s)) if !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()) => {
            Err(ConfigError::invalid(
                key,
                format!(
                    "must be at most {} (TOML's largest integer), got {s}",
                    i64::MAX
                ),
            ))
        }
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
