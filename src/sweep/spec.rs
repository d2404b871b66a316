//! Sweep files: `sweeps/NAME.toml` parsed into a [`SweepSpec`] (the first step of the data flow).
//!
//! A sweep names a preset, fixed overrides (`[set]`), `[grid]` axes (cartesian product), `[zip]`
//! axes (varied together), named `[ablations.NAME]` groups, a seed list and excludes. A group
//! may reach its own stages (`stages = [..]` inside it), pin a `[grid]` axis by setting its
//! key (its runs are then not repeated along that axis): how one sweep trains the metacontroller
//! over an α grid and runs RL at one α only, and override a `[set]` value for its runs. Every
//! key is a config key spelled as `--set` spells it, and is checked against [`Config`] while
//! parsing, so an unknown key, a type clash or a malformed file is reported with the file, line
//! and key before anything runs. Sections that the config does not have yet (`meta.*` before the
//! metacontroller lands) are unknown keys like any other; they start working when the section is
//! added to [`Config`], with no change here.
//!
//! `sweeps/example.toml` shows every feature of the format once.

use crate::config::Preset;
use crate::env::EnvKind;
use crate::stages::Config;
use serde::Deserialize;
use std::fmt;
use std::ops::Range;
use std::path::{Path, PathBuf};
use toml::de::{DeTable, DeValue, ValueDeserializer};
use toml::{Spanned, Value};

/// A sweep file, parsed and checked against the configuration's keys.
#[derive(Clone, Debug)]
pub struct SweepSpec {
    /// Where it was read from (named in errors).
    pub path: PathBuf,
    /// The file's text, kept so the store holds the exact sweep it ran.
    pub source: String,
    /// The sweep's name: its store is `results/NAME/`.
    pub name: String,
    /// The preset every run starts from.
    pub preset: Preset,
    /// The environment whose preset values every run starts from (`env = "ant"`; default grid).
    pub env: EnvKind,
    /// The stages each run must reach (their upstream stages are added); empty means every stage.
    pub stages: Vec<Spanned<String>>,
    /// Fixed overrides applied to every run.
    pub set: Vec<Entry>,
    /// Axes of the cartesian product, in file order.
    pub grid: Vec<Axis>,
    /// Axes varied together (all of one length).
    pub zip: Vec<Axis>,
    /// Named groups of overrides; each run takes exactly one group (none declared: no groups).
    pub ablations: Vec<Ablation>,
    /// Seeds each combination is repeated over (empty: the preset's seeds, once).
    pub seeds: Vec<u64>,
    /// The config keys a seed is written to; by default every key named `seed`.
    pub seed_keys: Vec<String>,
    /// Runs matching any of these (all keys equal) are dropped.
    pub exclude: Vec<Vec<Entry>>,
    /// Resources for `tempo submit`.
    pub slurm: SlurmSpec,
    /// Synthetic stages for testing the framework itself (see [`super::selftest`]).
    pub selftest: Option<super::selftest::SelfTest>,
}

/// One `key = value` of a sweep file, with where it was written.
#[derive(Clone, Debug)]
pub struct Entry {
    /// Dotted config key.
    pub key: String,
    /// The value as written.
    pub value: Value,
    /// Byte range of the value in the file.
    pub span: Range<usize>,
}

/// A varied key and its values.
#[derive(Clone, Debug)]
pub struct Axis {
    /// Dotted config key.
    pub key: String,
    /// The values it takes.
    pub values: Vec<Value>,
    /// Byte range of the value list in the file.
    pub span: Range<usize>,
}

/// A named group of overrides, e.g. `[ablations.forced] meta.forced_switch = true`.
#[derive(Clone, Debug)]
pub struct Ablation {
    /// The group's name (the `ablation` column of the index).
    pub name: String,
    /// Its overrides, applied after `[set]` (one that names a `[set]` key replaces that value
    /// for this group's runs). One that names a `[grid]` key pins that axis for this group: its
    /// runs take the pinned value and are not repeated along the axis.
    pub set: Vec<Entry>,
    /// The stages this group's runs reach (`stages = [..]` in the group); None: the sweep's.
    pub stages: Option<Vec<Spanned<String>>>,
}

impl Ablation {
    /// The value this group pins `key` to, if it sets it.
    pub fn pinned(&self, key: &str) -> Option<&Value> {
        self.set.iter().find(|e| e.key == key).map(|e| &e.value)
    }
}

/// Slurm resources: defaults plus per-stage overrides (`[slurm.stages.base]`).
#[derive(Clone, Debug, Default)]
pub struct SlurmSpec {
    /// Resources of every stage unless overridden.
    pub default: Resources,
    /// Per-stage overrides, by stage name.
    pub stages: std::collections::BTreeMap<String, Resources>,
}

/// What one Slurm array task asks for.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Resources {
    /// `--partition`.
    pub partition: Option<String>,
    /// `--cpus-per-task`; also the job's compute threads.
    pub cpus: Option<u32>,
    /// `--mem`, e.g. "4G".
    pub mem: Option<String>,
    /// `--time`, e.g. "01:00:00".
    pub time: Option<String>,
    /// `--gres=gpu:N`.
    pub gpus: Option<u32>,
    /// Extra `#SBATCH` lines, e.g. "--account=rl".
    #[serde(default)]
    pub extra: Vec<String>,
}

impl Resources {
    /// `self` with every field `over` sets replaced.
    pub fn merged(&self, over: &Resources) -> Resources {
        Resources {
            partition: over.partition.clone().or_else(|| self.partition.clone()),
            cpus: over.cpus.or(self.cpus),
            mem: over.mem.clone().or_else(|| self.mem.clone()),
            time: over.time.clone().or_else(|| self.time.clone()),
            gpus: over.gpus.or(self.gpus),
            extra: self.extra.iter().chain(&over.extra).cloned().collect(),
        }
    }
}

impl SlurmSpec {
    /// The resources of one stage's array tasks.
    pub fn for_stage(&self, stage: &str) -> Resources {
        match self.stages.get(stage) {
            Some(over) => self.default.merged(over),
            None => self.default.clone(),
        }
    }
}

/// A problem in a sweep file, located by file, line and key.
#[derive(Debug, Clone, PartialEq)]
pub struct SpecError {
    /// The sweep file.
    pub file: PathBuf,
    /// 1-based line, when the problem has a place in the file.
    pub line: Option<usize>,
    /// The key concerned, when there is one.
    pub key: Option<String>,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for SpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
        }
        if let Some(key) = &self.key {
            write!(f, ": key `{key}`")?;
        }
        write!(f, ": {}", self.message)
    }
}

impl std::error::Error for SpecError {}

/// Where errors point: the file and its text (to turn byte offsets into lines).
pub(crate) struct Locator<'a> {
    pub file: &'a Path,
    pub source: &'a str,
}

impl Locator<'_> {
    pub(crate) fn error(
        &self,
        span: Option<Range<usize>>,
        key: Option<&str>,
        message: impl Into<String>,
    ) -> SpecError {
        SpecError {
            file: self.file.to_path_buf(),
            line: span.map(|s| line_of(self.source, s.start)),
            key: key.map(str::to_string),
            message: message.into(),
        }
    }
}

fn line_of(source: &str, offset: usize) -> usize {
    source.as_bytes()[..offset.min(source.len())]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

const TOP_KEYS: &[&str] = &[
    "name",
    "preset",
    "env",
    "stages",
    "seeds",
    "seed_keys",
    "set",
    "grid",
    "zip",
    "ablations",
    "exclude",
    "slurm",
    "selftest",
];

impl SweepSpec {
    /// Reads and checks a sweep file.
    pub fn load(path: &Path) -> Result<SweepSpec, SpecError> {
        let source = std::fs::read_to_string(path).map_err(|e| SpecError {
            file: path.to_path_buf(),
            line: None,
            key: None,
            message: format!("cannot read: {e}"),
        })?;
        SweepSpec::parse(path, source)
    }

    /// Parses and checks sweep text; `path` is only used to name the file in errors.
    pub fn parse(path: &Path, source: String) -> Result<SweepSpec, SpecError> {
        let loc = Locator {
            file: path,
            source: &source,
        };
        let root = DeTable::parse(&source)
            .map_err(|e| loc.error(e.span(), None, e.message().to_string()))?
            .into_inner();
        for k in root.keys() {
            if !TOP_KEYS.contains(&k.get_ref().as_ref()) {
                return Err(loc.error(
                    Some(k.span()),
                    Some(k.get_ref()),
                    format!(
                        "unknown sweep key (expected one of {})",
                        TOP_KEYS.join(", ")
                    ),
                ));
            }
        }
        let preset = match root.get("preset") {
            Some(v) => string(&loc, "preset", v)?
                .parse::<Preset>()
                .map_err(|m| loc.error(Some(v.span()), Some("preset"), m))?,
            None => Preset::Cpu,
        };
        let env = match root.get("env") {
            Some(v) => string(&loc, "env", v)?
                .parse::<EnvKind>()
                .map_err(|m| loc.error(Some(v.span()), Some("env"), m))?,
            None => EnvKind::Grid,
        };
        let r = Reader {
            loc,
            root,
            base: Config::preset_for(preset, env),
        };
        let seeds = r.seeds()?;
        let spec = SweepSpec {
            path: path.to_path_buf(),
            source: source.clone(),
            name: r.name(path)?,
            preset,
            env,
            stages: r.stages()?,
            set: r.checked_entries("set")?,
            grid: r.axes("grid")?,
            zip: r.zip()?,
            ablations: r.ablations()?,
            seed_keys: r.seed_keys(!seeds.is_empty())?,
            seeds,
            exclude: r.exclude()?,
            slurm: match r.get("slurm") {
                Some(v) => slurm_spec(&r.loc, v)?,
                None => SlurmSpec::default(),
            },
            selftest: r
                .get("selftest")
                .map(|v| deserialize(&r.loc, "selftest", v))
                .transpose()?,
        };
        spec.check_disjoint(&r.loc)?;
        Ok(spec)
    }

    /// A key may be varied in one place only; otherwise which value wins would depend on order.
    fn check_disjoint(&self, loc: &Locator) -> Result<(), SpecError> {
        let mut owner: Vec<(&str, &str)> = Vec::new();
        let fixed = self.set.iter().map(|e| (&e.key, &e.span, "set"));
        let grid = self.grid.iter().map(|a| (&a.key, &a.span, "grid"));
        let zip = self.zip.iter().map(|a| (&a.key, &a.span, "zip"));
        let mut seen_ablation: Vec<&str> = Vec::new();
        let abl = self
            .ablations
            .iter()
            .flat_map(|g| g.set.iter().map(|e| (&e.key, &e.span, "ablations")));
        for (key, span, place) in fixed.chain(grid).chain(zip).chain(abl) {
            if place == "ablations" {
                // Several groups may set the same key; that is what groups are for. A group
                // may also pin a grid axis (see `Ablation::set`) or override a `[set]` value
                // for its runs (groups apply after it, so there is no question which wins).
                if seen_ablation.contains(&key.as_str())
                    || self.set.iter().any(|e| e.key == *key)
                    || self.grid.iter().any(|a| a.key == *key)
                {
                    continue;
                }
                seen_ablation.push(key);
            }
            let seed_clash = !self.seeds.is_empty() && self.seed_keys.contains(key);
            if let Some((_, other)) = owner.iter().find(|(k, _)| *k == key.as_str()) {
                return Err(loc.error(
                    Some(span.clone()),
                    Some(key),
                    format!("is set in both [{other}] and [{place}]; vary a key in one place"),
                ));
            }
            if seed_clash {
                return Err(loc.error(
                    Some(span.clone()),
                    Some(key),
                    format!("is a seed key (seeds = […]) and also set in [{place}]"),
                ));
            }
            owner.push((key, place));
        }
        Ok(())
    }

    /// The byte range where a config key is given a value, if the file names it.
    pub(crate) fn span_of(&self, key: &str) -> Option<Range<usize>> {
        let entry = |e: &Entry| (e.key == key).then(|| e.span.clone());
        let axis = |a: &Axis| (a.key == key).then(|| a.span.clone());
        self.set
            .iter()
            .find_map(entry)
            .or_else(|| self.grid.iter().find_map(axis))
            .or_else(|| self.zip.iter().find_map(axis))
            .or_else(|| {
                self.ablations
                    .iter()
                    .find_map(|g| g.set.iter().find_map(entry))
            })
    }

    pub(crate) fn locator(&self) -> Locator<'_> {
        Locator {
            file: &self.path,
            source: &self.source,
        }
    }
}

/// A sweep file's top-level table being read, with the preset's configuration that every
/// config key in it is checked against.
struct Reader<'a> {
    loc: Locator<'a>,
    root: DeTable<'a>,
    base: Config,
}

impl<'a> Reader<'a> {
    fn get(&self, key: &str) -> Option<&Spanned<DeValue<'a>>> {
        self.root.get(key)
    }

    /// An entry must name a config key and hold a value of its type.
    fn check(&self, e: &Entry) -> Result<(), SpecError> {
        let mut c = self.base.clone();
        c.set_value(&e.key, e.value.clone()).map_err(|err| {
            self.loc
                .error(Some(e.span.clone()), Some(&e.key), err.to_string())
        })
    }

    /// `name`, or the file's stem; it must be able to name a folder.
    fn name(&self, path: &Path) -> Result<String, SpecError> {
        let name = match self.get("name") {
            Some(v) => string(&self.loc, "name", v)?,
            None => path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .ok_or_else(|| {
                    self.loc
                        .error(None, Some("name"), "no name and no file name")
                })?,
        };
        if name.is_empty()
            || name.contains(['/', '\\'])
            || name.starts_with('.')
            || name.chars().any(char::is_control)
        {
            return Err(self.loc.error(
                self.get("name").map(Spanned::span),
                Some("name"),
                format!("{name:?} cannot name a folder under results/ (no `/`, `\\`, leading `.` or control characters)"),
            ));
        }
        Ok(name)
    }

    fn stages(&self) -> Result<Vec<Spanned<String>>, SpecError> {
        match self.get("stages") {
            Some(v) => stage_list(&self.loc, "stages", v),
            None => Ok(vec![]),
        }
    }

    /// The entries of a table, each checked against the configuration.
    fn checked_entries(&self, section: &str) -> Result<Vec<Entry>, SpecError> {
        let set = entries(&self.loc, self.get(section), section)?;
        set.iter().try_for_each(|e| self.check(e))?;
        Ok(set)
    }

    /// `[grid]` or `[zip]`: each key with a non-empty list of values of its type.
    fn axes(&self, section: &str) -> Result<Vec<Axis>, SpecError> {
        entries(&self.loc, self.get(section), section)?
            .into_iter()
            .map(|e| {
                let values = match e.value {
                    Value::Array(a) if !a.is_empty() => a,
                    other => {
                        return Err(self.loc.error(
                            Some(e.span),
                            Some(&e.key),
                            format!(
                                "a {section} axis needs a non-empty list of values, got `{other}`"
                            ),
                        ));
                    }
                };
                for v in &values {
                    self.check(&Entry {
                        key: e.key.clone(),
                        value: v.clone(),
                        span: e.span.clone(),
                    })?;
                }
                Ok(Axis {
                    key: e.key,
                    values,
                    span: e.span,
                })
            })
            .collect()
    }

    /// `[zip]` axes vary together, so they need one length.
    fn zip(&self) -> Result<Vec<Axis>, SpecError> {
        let zip = self.axes("zip")?;
        if let Some(first) = zip.first() {
            for a in &zip[1..] {
                if a.values.len() != first.values.len() {
                    return Err(self.loc.error(
                        Some(a.span.clone()),
                        Some(&a.key),
                        format!(
                            "zip axes vary together and need equal lengths: `{}` has {}, `{}` has {}",
                            first.key,
                            first.values.len(),
                            a.key,
                            a.values.len()
                        ),
                    ));
                }
            }
        }
        Ok(zip)
    }

    fn ablations(&self) -> Result<Vec<Ablation>, SpecError> {
        let mut ablations = Vec::new();
        if let Some(v) = self.get("ablations") {
            for (name, group) in table(&self.loc, "ablations", v)?.iter() {
                let label = format!("ablations.{}", name.get_ref());
                let mut rest = table(&self.loc, &label, group)?.clone();
                let stages = match rest.remove("stages") {
                    Some(v) => {
                        let key = format!("{label}.stages");
                        let list = stage_list(&self.loc, &key, &v)?;
                        if list.is_empty() {
                            return Err(self.loc.error(
                                Some(v.span()),
                                Some(&key),
                                "names no stage (leave it out to reach the sweep's stages)",
                            ));
                        }
                        Some(list)
                    }
                    None => None,
                };
                let rest = Spanned::new(group.span(), DeValue::Table(rest));
                let set = entries(&self.loc, Some(&rest), &label)?;
                set.iter().try_for_each(|e| self.check(e))?;
                ablations.push(Ablation {
                    name: name.get_ref().to_string(),
                    set,
                    stages,
                });
            }
        }
        Ok(ablations)
    }

    fn seeds(&self) -> Result<Vec<u64>, SpecError> {
        match self.get("seeds") {
            Some(v) => array(&self.loc, "seeds", v)?
                .iter()
                .map(|s| {
                    deserialize::<u64>(&self.loc, "seeds", s).map_err(|_| {
                        self.loc.error(
                            Some(s.span()),
                            Some("seeds"),
                            "seeds must be non-negative integers",
                        )
                    })
                })
                .collect(),
            None => Ok(vec![]),
        }
    }

    /// The keys seeds are written to: `seed_keys`, or every key named `seed`.
    fn seed_keys(&self, seeded: bool) -> Result<Vec<String>, SpecError> {
        let keys: Vec<String> = match self.get("seed_keys") {
            Some(v) => array(&self.loc, "seed_keys", v)?
                .iter()
                .map(|s| {
                    let key = string(&self.loc, "seed_keys", s)?;
                    self.check(&Entry {
                        key: key.clone(),
                        value: Value::Integer(0),
                        span: s.span(),
                    })?;
                    Ok(key)
                })
                .collect::<Result<_, SpecError>>()?,
            None => self
                .base
                .keys()
                .into_iter()
                .filter(|k| k == "seed" || k.ends_with(".seed"))
                .collect(),
        };
        if seeded && keys.is_empty() {
            return Err(self.loc.error(
                self.get("seeds").map(Spanned::span),
                Some("seeds"),
                "the configuration has no key named `seed` to write seeds to; list them in seed_keys",
            ));
        }
        Ok(keys)
    }

    /// `[[exclude]]` filters: config keys (checked) or the labels `ablation` and `seed`.
    fn exclude(&self) -> Result<Vec<Vec<Entry>>, SpecError> {
        let mut exclude = Vec::new();
        if let Some(v) = self.get("exclude") {
            for item in array(&self.loc, "exclude", v)?.iter() {
                table(&self.loc, "exclude", item)?;
                let filter = entries(&self.loc, Some(item), "exclude")?;
                for e in filter.iter().filter(|e| !is_label(&e.key)) {
                    self.check(e)?;
                }
                exclude.push(filter);
            }
        }
        Ok(exclude)
    }
}

/// Exclude filters may name the run labels `ablation` and `seed` besides config keys.
pub(crate) fn is_label(key: &str) -> bool {
    key == "ablation" || key == "seed"
}

fn string(loc: &Locator, key: &str, v: &Spanned<DeValue>) -> Result<String, SpecError> {
    v.get_ref().as_str().map(str::to_string).ok_or_else(|| {
        loc.error(
            Some(v.span()),
            Some(key),
            format!("expected a string, got {}", v.get_ref().type_str()),
        )
    })
}

fn array<'a, 'i>(
    loc: &Locator,
    key: &str,
    v: &'a Spanned<DeValue<'i>>,
) -> Result<&'a [Spanned<DeValue<'i>>], SpecError> {
    v.get_ref().as_array().map(|a| &a[..]).ok_or_else(|| {
        loc.error(
            Some(v.span()),
            Some(key),
            format!("expected a list, got {}", v.get_ref().type_str()),
        )
    })
}

fn table<'a, 'i>(
    loc: &Locator,
    key: &str,
    v: &'a Spanned<DeValue<'i>>,
) -> Result<&'a DeTable<'i>, SpecError> {
    v.get_ref().as_table().ok_or_else(|| {
        loc.error(
            Some(v.span()),
            Some(key),
            format!("expected a table, got {}", v.get_ref().type_str()),
        )
    })
}

fn deserialize<'de, T: Deserialize<'de>>(
    loc: &Locator,
    key: &str,
    v: &Spanned<DeValue<'de>>,
) -> Result<T, SpecError> {
    T::deserialize(ValueDeserializer::from(v.clone())).map_err(|e| {
        loc.error(
            Some(e.span().unwrap_or(v.span())),
            Some(key),
            e.message().to_string(),
        )
    })
}

/// A list of stage names, each with where it was written.
fn stage_list(
    loc: &Locator,
    key: &str,
    v: &Spanned<DeValue>,
) -> Result<Vec<Spanned<String>>, SpecError> {
    array(loc, key, v)?
        .iter()
        .map(|s| Ok(Spanned::new(s.span(), string(loc, key, s)?)))
        .collect()
}

/// `[slurm]`: its own keys are the default resources, `[slurm.stages.NAME]` override them.
/// Read field by field (not with serde's flatten) so a bad value is reported at its own line.
fn slurm_spec(loc: &Locator, v: &Spanned<DeValue>) -> Result<SlurmSpec, SpecError> {
    let mut defaults = DeTable::new();
    let mut stages = std::collections::BTreeMap::new();
    for (k, x) in table(loc, "slurm", v)?.iter() {
        if k.get_ref() != "stages" {
            defaults.insert(k.clone(), x.clone());
            continue;
        }
        for (stage, over) in table(loc, "slurm.stages", x)?.iter() {
            let key = format!("slurm.stages.{}", stage.get_ref());
            stages.insert(stage.get_ref().to_string(), deserialize(loc, &key, over)?);
        }
    }
    let default = deserialize(
        loc,
        "slurm",
        &Spanned::new(v.span(), DeValue::Table(defaults)),
    )?;
    Ok(SlurmSpec { default, stages })
}

/// The leaves of a table as dotted keys: `[grid] meta.kl_weight = [..]` and
/// `[grid.meta] kl_weight = [..]` both give `meta.kl_weight`.
fn entries(
    loc: &Locator,
    v: Option<&Spanned<DeValue>>,
    section: &str,
) -> Result<Vec<Entry>, SpecError> {
    let mut out = Vec::new();
    if let Some(v) = v {
        flatten(loc, table(loc, section, v)?, "", &mut out)?;
    }
    Ok(out)
}

fn flatten(
    loc: &Locator,
    t: &DeTable,
    prefix: &str,
    out: &mut Vec<Entry>,
) -> Result<(), SpecError> {
    for (k, v) in t.iter() {
        let key = if prefix.is_empty() {
            k.get_ref().to_string()
        } else {
            format!("{prefix}.{}", k.get_ref())
        };
        match v.get_ref() {
            DeValue::Table(inner) => flatten(loc, inner, &key, out)?,
            _ => out.push(Entry {
                value: deserialize(loc, &key, v)?,
                span: v.span(),
                key,
            }),
        }
    }
    Ok(())
}
