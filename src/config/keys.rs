//! Config keys as data: every key's doc line and valid range ([`Key`], [`Range`]), declared with
//! the section's struct by [`section!`](crate::section), so `tempo config keys` and validation
//! read the same table.

use super::ConfigError;
use std::fmt;

/// One key of a section: what `tempo config keys` prints and what validation checks.
#[derive(Clone, Copy, Debug)]
pub struct Key {
    /// The key within its section (`steps`).
    pub name: &'static str,
    /// Its doc comment.
    pub doc: &'static str,
    /// The values it accepts, when it is a number.
    pub range: Option<Range>,
    /// For a key added after stores existed (`#[since = …]`): the value at which its stage does
    /// what it did before the key existed. A stored section without the key reads as this
    /// value, and a job hash leaves the key out at this value, so adding a key orphans no job.
    pub since: Option<fn() -> toml::Value>,
}

impl Key {
    /// Whether the section `table` holds this key at its [`since`](Key::since) value.
    pub fn at_since(&self, table: &toml::Table) -> bool {
        self.since
            .is_some_and(|since| table.get(self.name) == Some(&since()))
    }

    /// The doc comment as one line.
    pub fn doc_line(&self) -> String {
        self.doc.split_whitespace().collect::<Vec<_>>().join(" ")
    }
}

/// The valid values of a numeric key. Floats must also be finite (no NaN, no infinity).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Range {
    /// An integer in `min..=max` (no upper bound when `max` is `None`).
    Int { min: i64, max: Option<i64> },
    /// A finite number between `lo` and `hi`; each end open or closed.
    Float {
        lo: f64,
        lo_open: bool,
        hi: f64,
        hi_open: bool,
    },
}

/// An integer of at least `min`.
pub const fn at_least(min: i64) -> Range {
    Range::Int { min, max: None }
}

/// An integer in `min..=max`.
pub const fn ints(min: i64, max: i64) -> Range {
    Range::Int {
        min,
        max: Some(max),
    }
}

/// A number in `[lo, hi]` (`hi` may be infinite: any finite number from `lo` on).
pub const fn closed(lo: f64, hi: f64) -> Range {
    Range::Float {
        lo,
        lo_open: false,
        hi,
        hi_open: false,
    }
}

/// A number in `[lo, hi)`.
pub const fn half_open(lo: f64, hi: f64) -> Range {
    Range::Float {
        lo,
        lo_open: false,
        hi,
        hi_open: true,
    }
}

/// A number in `(lo, hi)`.
pub const fn open(lo: f64, hi: f64) -> Range {
    Range::Float {
        lo,
        lo_open: true,
        hi,
        hi_open: true,
    }
}

/// A number in `(lo, hi]`.
pub const fn open_closed(lo: f64, hi: f64) -> Range {
    Range::Float {
        lo,
        lo_open: true,
        hi,
        hi_open: false,
    }
}

impl Range {
    /// Checks `value` (a TOML integer or float), naming `key` in the error.
    pub fn check(&self, key: &str, value: &toml::Value) -> Result<(), ConfigError> {
        let bad = || ConfigError::Invalid {
            key: key.to_string(),
            message: format!("must be {self}, got {value}"),
        };
        let ok = match (*self, value) {
            (Range::Int { min, max }, toml::Value::Integer(v)) => {
                *v >= min && max.is_none_or(|m| *v <= m)
            }
            (
                Range::Float {
                    lo,
                    lo_open,
                    hi,
                    hi_open,
                },
                toml::Value::Float(v),
            ) => {
                v.is_finite()
                    && if lo_open { *v > lo } else { *v >= lo }
                    && if hi_open { *v < hi } else { *v <= hi }
            }
            (_, toml::Value::Integer(_) | toml::Value::Float(_)) => {
                return Err(ConfigError::invalid(
                    key,
                    format!("its declared range {self} does not fit its value {value}"),
                ));
            }
            _ => return Ok(()),
        };
        if ok { Ok(()) } else { Err(bad()) }
    }
}

impl fmt::Display for Range {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Range::Int { min, max: None } => write!(f, "≥ {min}"),
            Range::Int { min, max: Some(m) } => write!(f, "in {min}..={m}"),
            Range::Float {
                lo,
                lo_open,
                hi,
                hi_open,
            } => {
                if hi.is_infinite() {
                    return write!(f, "{} {lo} (finite)", if lo_open { ">" } else { "≥" });
                }
                let (l, r) = (
                    if lo_open { '(' } else { '[' },
                    if hi_open { ')' } else { ']' },
                );
                write!(f, "in {l}{lo}, {hi}{r}")
            }
        }
    }
}

/// Removes from a section's table the keys that sit at their [`since`](Key::since) value: the
/// section as stores made before those keys existed hold it (job hashes, a dataset's metadata).
pub fn remove_since_values(table: &mut toml::Table, keys: &[Key]) {
    for key in keys {
        if key.at_since(table) {
            table.remove(key.name);
        }
    }
}

/// Declares a config section: the struct (serde, unknown keys refused) and its key table
/// ([`Keys::KEYS`](crate::config::Keys): each field's name, doc comment and `#[range = …]`, in
/// declaration order). A key added to a section that stores already hold is declared with
/// `#[since = VALUE]` (after any range), its value before it existed ([`Key::since`]); every other
/// key must be present in a stored section.
///
/// ```ignore
/// section! {
///     /// Linear probes of the subgoal.
///     pub struct ProbeConfig {
///         /// Optimiser steps per layer.
///         #[range = at_least(1)]
///         pub steps: usize,
///     }
/// }
/// ```
#[macro_export]
macro_rules! section {
    (
        $(#[doc = $doc:literal])*
        pub struct $name:ident {
            $(
                $(#[doc = $fdoc:literal])*
                $(#[range = $range:expr])?
                $(#[since = $since:expr])?
                pub $field:ident : $ty:ty
            ),* $(,)?
        }
    ) => {
        $(#[doc = $doc])*
        #[derive(Clone, Debug, PartialEq, serde::Serialize)]
        pub struct $name {
            $( $(#[doc = $fdoc])* pub $field: $ty, )*
        }

        // Read through a table of optional fields, so that a missing `since` key takes its
        // value before it existed and any other missing key is an error naming it.
        const _: () = {
            #[derive(serde::Deserialize)]
            #[serde(deny_unknown_fields)]
            struct Stored {
                $( $field: Option<$ty>, )*
            }

            impl<'de> serde::Deserialize<'de> for $name {
                fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                    let stored = Stored::deserialize(d)?;
                    Ok($name {
                        $( $field: match stored.$field {
                            Some(v) => v,
                            None => $crate::section!(@missing D $field $($since)?),
                        }, )*
                    })
                }
            }
        };

        impl $crate::config::Keys for $name {
            const KEYS: &'static [$crate::config::Key] = &[$(
                $crate::config::Key {
                    name: stringify!($field),
                    doc: concat!($($fdoc, " ",)*),
                    range: $crate::section!(@range $($range)?),
                    since: $crate::section!(@since $ty, $($since)?),
                }
            ),*];
        }

        impl $crate::config::Fields for $name {
            fn to_value(&self) -> toml::Value {
                toml::Value::try_from(self).expect("a section always serialises")
            }

            fn field(&self, name: &str) -> Option<toml::Value> {
                match name {
                    $( stringify!($field) => toml::Value::try_from(&self.$field).ok(), )*
                    _ => None,
                }
            }

            fn set_field(&mut self, name: &str, value: toml::Value) -> Result<(), String> {
                match name {
                    $( stringify!($field) => {
                        self.$field = value
                            .try_into()
                            .map_err(|e: toml::de::Error| e.message().to_string())?;
                        Ok(())
                    } )*
                    _ => Err(format!("no key `{name}`")),
                }
            }
        }
    };
    (@missing $d:ident $field:ident) => {
        return Err(<$d::Error as serde::de::Error>::missing_field(stringify!($field)))
    };
    (@missing $d:ident $field:ident $since:expr) => { $since };
    (@since $ty:ty,) => { None };
    (@since $ty:ty, $since:expr) => {
        Some(|| {
            let v: $ty = $since;
            toml::Value::try_from(v).expect("a key's value always serialises")
        })
    };
    (@range) => { None };
    (@range $range:expr) => {{
        #[allow(unused_imports)]
        use $crate::config::keys::*;
        Some($range)
    }};
}
