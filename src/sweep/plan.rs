//! Expansion and planning: a [`SweepSpec`] becomes runs (one resolved [`Config`] each), and the
//! runs become a DAG of stage jobs ("expand" and "plan" in the data flow).
//!
//! A job is identified by the hash of (stage name, stage version, store format, the stage's
//! config section, its upstream job ids). Runs that agree on everything a stage reads share its
//! job, so a dataset used by forty metacontroller runs is generated once, and a finished job is
//! recognised by its id alone: that is what makes caching, resume and concurrent workers safe.

use super::spec::{SpecError, SweepSpec, is_label};
use crate::stages::{Config, Registry};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use toml::Value;

/// Version of the store layout and of the hash recipe; bump to invalidate every stored job.
pub const FORMAT_VERSION: u32 = 1;

/// A run's coordinates, in file order: grid and zip axis values, `ablation`, `seed`.
pub type Labels = Vec<(String, Value)>;

/// One point of the sweep: a resolved configuration and the jobs it needs.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Run {
    /// Position in the expansion (stable for a given sweep file).
    pub index: usize,
    /// The run's coordinates.
    pub labels: Labels,
    /// The run's configuration.
    pub config: Config,
    /// Job id per stage.
    pub jobs: BTreeMap<String, String>,
}

/// One stage job of the DAG, shared by every run that needs it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Job {
    /// `STAGE-HASH16`: the job's folder name in the store.
    pub id: String,
    /// The stage that runs it.
    pub stage: String,
    /// The full SHA-256 of the hashed description.
    pub hash: String,
    /// The config section the hash covers.
    pub section: Value,
    /// The configuration of the first run that needs it.
    pub config: Config,
    /// Upstream job id per upstream stage.
    pub upstream: BTreeMap<String, String>,
    /// 0 for jobs without upstream, else 1 + the deepest upstream's level.
    pub level: usize,
    /// Indices of the runs that need it.
    pub runs: Vec<usize>,
}

/// Runs and their deduplicated jobs; `jobs` is in dependency order (upstream first).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Plan {
    /// The sweep's name.
    pub name: String,
    /// Every run after excludes and `--only` filters.
    pub runs: Vec<Run>,
    /// Every distinct job.
    pub jobs: Vec<Job>,
}

impl Plan {
    /// Job id → position in `jobs`.
    pub fn positions(&self) -> HashMap<&str, usize> {
        self.jobs
            .iter()
            .enumerate()
            .map(|(i, j)| (j.id.as_str(), i))
            .collect()
    }

    /// Stage names in the order they first appear (pipeline order), with job counts.
    pub fn stage_counts(&self) -> Vec<(String, usize)> {
        let mut out: Vec<(String, usize)> = Vec::new();
        for j in &self.jobs {
            match out.iter_mut().find(|(s, _)| *s == j.stage) {
                Some((_, n)) => *n += 1,
                None => out.push((j.stage.clone(), 1)),
            }
        }
        out
    }
}

/// `--only key=value`: keep runs whose label or config key shows that value.
#[derive(Clone, Debug)]
pub struct Only {
    key: String,
    text: String,
}

impl std::str::FromStr for Only {
    type Err = String;
    fn from_str(s: &str) -> Result<Only, String> {
        let (k, v) = s
            .split_once('=')
            .ok_or_else(|| format!("`{s}` is not key=value (e.g. --only data.seed=1)"))?;
        Ok(Only {
            key: k.trim().to_string(),
            text: v.trim().to_string(),
        })
    }
}

/// Expands the sweep into runs and plans their jobs.
pub fn plan(spec: &SweepSpec, registry: &Registry, only: &[Only]) -> Result<Plan, SpecError> {
    let loc = spec.locator();
    let targets: Vec<String> = if spec.stages.is_empty() {
        registry.names().into_iter().map(String::from).collect()
    } else {
        spec.stages.iter().map(|s| s.get_ref().clone()).collect()
    };
    let group_stages = spec
        .ablations
        .iter()
        .flat_map(|g| g.stages.iter().flatten());
    for s in spec.stages.iter().chain(group_stages) {
        if registry.get(s.get_ref()).is_none() {
            return Err(loc.error(
                Some(s.span()),
                Some("stages"),
                format!(
                    "unknown stage `{}` (stages here: {})",
                    s.get_ref(),
                    registry.names().join(", ")
                ),
            ));
        }
    }
    for stage in spec.slurm.stages.keys() {
        if registry.get(stage).is_none() {
            return Err(loc.error(
                None,
                Some(&format!("slurm.stages.{stage}")),
                format!(
                    "no stage `{stage}` (stages here: {})",
                    registry.names().join(", ")
                ),
            ));
        }
    }
    if targets.is_empty() {
        return Err(loc.error(None, Some("stages"), "no stages to run"));
    }
    for o in only {
        if !is_label(&o.key) && Config::preset(spec.preset).get(&o.key).is_err() {
            return Err(SpecError {
                file: spec.path.clone(),
                line: None,
                key: Some(o.key.clone()),
                message: "--only names neither a config key nor `ablation`/`seed`".into(),
            });
        }
    }

    let mut planner = Planner {
        registry,
        jobs: Vec::new(),
        by_hash: HashMap::new(),
    };
    let mut runs = Vec::new();
    // The values each `--only` key takes over the sweep's runs, for the error when none match.
    let mut only_values: Vec<BTreeSet<String>> = vec![BTreeSet::new(); only.len()];
    for (labels, config) in expand(spec)? {
        let run = Run {
            index: runs.len(),
            labels,
            config,
            jobs: BTreeMap::new(),
        };
        if spec.exclude.iter().any(|f| {
            f.iter()
                .all(|e| run_value(&run, &e.key).is_some_and(|v| same(&v, &e.value)))
        }) {
            continue;
        }
        for (o, values) in only.iter().zip(&mut only_values) {
            if let Some(v) = run_value(&run, &o.key) {
                values.insert(display_value(&v));
            }
        }
        if !only
            .iter()
            .all(|o| run_value(&run, &o.key).is_some_and(|v| matches_text(&v, &o.text)))
        {
            continue;
        }
        let mut run = run;
        let ablation = run
            .labels
            .iter()
            .find(|(k, _)| k == "ablation")
            .and_then(|(_, v)| v.as_str())
            .and_then(|name| spec.ablations.iter().find(|g| g.name == name));
        let group_targets: Option<Vec<String>> = ablation
            .and_then(|g| g.stages.as_ref())
            .map(|st| st.iter().map(|s| s.get_ref().clone()).collect());
        for t in group_targets.as_ref().unwrap_or(&targets) {
            planner
                .job(t, &mut run, &mut Vec::new())
                .map_err(|m| loc.error(None, Some("stages"), m))?;
        }
        for j in run.jobs.values() {
            let i = planner.by_hash[j];
            planner.jobs[i].runs.push(run.index);
        }
        runs.push(run);
    }
    if runs.is_empty() && !only.is_empty() {
        let takes: Vec<String> = only
            .iter()
            .zip(&only_values)
            .map(|(o, values)| {
                let v: Vec<&str> = values.iter().map(String::as_str).collect();
                format!("{} takes {}", o.key, v.join(", "))
            })
            .collect();
        let asked: Vec<String> = only
            .iter()
            .map(|o| format!("{}={}", o.key, o.text))
            .collect();
        return Err(SpecError {
            file: spec.path.clone(),
            line: None,
            key: None,
            message: format!(
                "--only {} matches none of the sweep's runs ({})",
                asked.join(" --only "),
                takes.join("; ")
            ),
        });
    }
    Ok(Plan {
        name: spec.name.clone(),
        runs,
        jobs: planner.jobs,
    })
}

/// A value as `--only` would write it (strings without quotes).
fn display_value(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// Every combination of grid × zip × ablation × seed, resolved and validated, in a stable order.
pub fn expand(spec: &SweepSpec) -> Result<Vec<(Labels, Config)>, SpecError> {
    let loc = spec.locator();
    let base = {
        let mut c = Config::preset(spec.preset);
        for e in &spec.set {
            c.set_value(&e.key, e.value.clone())
                .expect("checked when parsing");
        }
        c
    };
    let zip_len = spec.zip.first().map_or(1, |a| a.values.len());
    let ablations: Vec<Option<&super::spec::Ablation>> = if spec.ablations.is_empty() {
        vec![None]
    } else {
        spec.ablations.iter().map(Some).collect()
    };
    let seeds: Vec<Option<u64>> = if spec.seeds.is_empty() {
        vec![None]
    } else {
        spec.seeds.iter().copied().map(Some).collect()
    };

    let mut out = Vec::new();
    let mut point = vec![0usize; spec.grid.len()];
    loop {
        for z in 0..zip_len {
            for ablation in &ablations {
                // A group that pins a grid axis runs at the axis's first point only.
                let pinned = |key: &str| ablation.and_then(|g| g.pinned(key));
                if spec
                    .grid
                    .iter()
                    .zip(&point)
                    .any(|(a, &i)| i > 0 && pinned(&a.key).is_some())
                {
                    continue;
                }
                for seed in &seeds {
                    let mut config = base.clone();
                    let mut labels = Vec::new();
                    let varied = spec
                        .grid
                        .iter()
                        .zip(&point)
                        .map(|(a, &i)| (&a.key, pinned(&a.key).unwrap_or(&a.values[i])))
                        .chain(spec.zip.iter().map(|a| (&a.key, &a.values[z])));
                    for (key, value) in varied {
                        config
                            .set_value(key, value.clone())
                            .expect("checked when parsing");
                        labels.push((key.clone(), value.clone()));
                    }
                    if let Some(g) = ablation {
                        for e in &g.set {
                            config
                                .set_value(&e.key, e.value.clone())
                                .expect("checked when parsing");
                        }
                        labels.push(("ablation".into(), Value::String(g.name.clone())));
                    }
                    if let Some(s) = seed {
                        for key in &spec.seed_keys {
                            config
                                .set_value(key, Value::Integer(*s as i64))
                                .expect("checked when parsing");
                        }
                        labels.push(("seed".into(), Value::Integer(*s as i64)));
                    }
                    config.validate().map_err(|e| {
                        let key = e.key();
                        let span = key.and_then(|k| spec.span_of(k));
                        loc.error(
                            span,
                            key,
                            format!("in the run with {}: {e}", describe(&labels)),
                        )
                    })?;
                    out.push((labels, config));
                }
            }
        }
        // Advance the grid odometer, last axis fastest.
        let mut axis = spec.grid.len();
        loop {
            if axis == 0 {
                return Ok(out);
            }
            axis -= 1;
            point[axis] += 1;
            if point[axis] < spec.grid[axis].values.len() {
                break;
            }
            point[axis] = 0;
        }
    }
}

/// `key=value, key=value` for messages.
pub fn describe(labels: &[(String, Value)]) -> String {
    if labels.is_empty() {
        return "the sweep's fixed settings".into();
    }
    labels
        .iter()
        .map(|(k, v)| format!("{k}={v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

struct Planner<'r> {
    registry: &'r Registry,
    jobs: Vec<Job>,
    by_hash: HashMap<String, usize>,
}

impl Planner<'_> {
    /// The id of `stage`'s job for this run, planning it (and its upstream) if new.
    fn job(
        &mut self,
        stage: &str,
        run: &mut Run,
        path: &mut Vec<String>,
    ) -> Result<String, String> {
        if let Some(id) = run.jobs.get(stage) {
            return Ok(id.clone());
        }
        if path.iter().any(|s| s == stage) {
            return Err(format!(
                "stages form a cycle: {} → {stage}",
                path.join(" → ")
            ));
        }
        let s = self.registry.get(stage).ok_or_else(|| {
            format!(
                "stage `{}` needs unknown stage `{stage}`",
                path.last().map_or("?", |s| s)
            )
        })?;
        path.push(stage.to_string());
        let mut upstream = BTreeMap::new();
        for u in s.upstream(&run.config) {
            upstream.insert(u.to_string(), self.job(u, run, path)?);
        }
        path.pop();
        let section = s.section(&run.config);
        let hash = job_hash(stage, s.version(), &section, &upstream);
        let id = format!("{stage}-{}", &hash[..16]);
        if !self.by_hash.contains_key(&id) {
            let level = upstream
                .values()
                .map(|u| self.jobs[self.by_hash[u]].level + 1)
                .max()
                .unwrap_or(0);
            self.by_hash.insert(id.clone(), self.jobs.len());
            self.jobs.push(Job {
                id: id.clone(),
                stage: stage.to_string(),
                hash,
                section,
                config: run.config.clone(),
                upstream,
                level,
                runs: vec![],
            });
        }
        run.jobs.insert(stage.to_string(), id.clone());
        Ok(id)
    }
}

/// SHA-256 (hex) of a job's description; see the module doc for what it covers.
pub fn job_hash(
    stage: &str,
    version: u32,
    section: &Value,
    upstream: &BTreeMap<String, String>,
) -> String {
    let mut text = format!("tempo-job format={FORMAT_VERSION}\nstage={stage}\nversion={version}\n");
    text.push_str("section=");
    canonical(section, &mut text);
    for (s, id) in upstream {
        text.push_str(&format!("\nupstream {s}={id}"));
    }
    let digest = Sha256::digest(text.as_bytes());
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// A spelling of a TOML value that does not depend on key order or formatting.
fn canonical(v: &Value, out: &mut String) {
    match v {
        Value::String(s) => out.push_str(&serde_json::to_string(s).expect("a string serialises")),
        Value::Integer(i) => out.push_str(&i.to_string()),
        // `{:?}` is the shortest text that reads back to the same f64, and keeps `1.0` ≠ `1`.
        Value::Float(f) => out.push_str(&format!("{f:?}")),
        Value::Boolean(b) => out.push_str(&b.to_string()),
        Value::Datetime(d) => out.push_str(&d.to_string()),
        Value::Array(a) => {
            out.push('[');
            for (i, x) in a.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                canonical(x, out);
            }
            out.push(']');
        }
        Value::Table(t) => {
            let mut keys: Vec<&String> = t.keys().collect();
            keys.sort();
            out.push('{');
            for (i, k) in keys.into_iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&serde_json::to_string(k).expect("a string serialises"));
                out.push(':');
                canonical(&t[k], out);
            }
            out.push('}');
        }
    }
}

/// A run's value for a filter key: its label (`ablation`, `seed`, an axis), else its config.
fn run_value(run: &Run, key: &str) -> Option<Value> {
    run.labels
        .iter()
        .find(|(k, _)| k == key)
        .map(|(_, v)| v.clone())
        .or_else(|| run.config.get(key).ok())
}

/// Equality that lets `1` match `1.0`, as config keys accept either for numbers.
fn same(a: &Value, b: &Value) -> bool {
    match (
        a.as_float().or(a.as_integer().map(|i| i as f64)),
        b.as_float().or(b.as_integer().map(|i| i as f64)),
    ) {
        (Some(x), Some(y)) => x == y,
        _ => a == b,
    }
}

/// Does command-line text (`--only key=TEXT`) denote this value?
fn matches_text(v: &Value, text: &str) -> bool {
    match v {
        Value::String(s) => s == text || v.to_string() == text,
        Value::Integer(_) | Value::Float(_) => {
            text.parse::<f64>().is_ok_and(|x| same(v, &Value::Float(x)))
        }
        other => other.to_string() == text,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canonical_ignores_key_order_but_not_types() {
        let a: Value = toml::from_str::<toml::Table>("x = 1\ny = 2.0")
            .unwrap()
            .into();
        let b: Value = toml::from_str::<toml::Table>("y = 2.0\nx = 1")
            .unwrap()
            .into();
        let c: Value = toml::from_str::<toml::Table>("y = 2\nx = 1")
            .unwrap()
            .into();
        let none = BTreeMap::new();
        assert_eq!(job_hash("s", 1, &a, &none), job_hash("s", 1, &b, &none));
        assert_ne!(job_hash("s", 1, &a, &none), job_hash("s", 1, &c, &none));
        assert_ne!(job_hash("s", 1, &a, &none), job_hash("s", 2, &a, &none));
        assert_ne!(job_hash("s", 1, &a, &none), job_hash("t", 1, &a, &none));
    }

    /// The recipe is part of the store format: if this changes, stored jobs are orphaned, so
    /// bump FORMAT_VERSION on purpose rather than by accident.
    #[test]
    fn hash_recipe_is_pinned() {
        let section: Value =
            toml::from_str::<toml::Table>("a = 1\nb = [0.5, \"x\"]\n[c]\nd = true")
                .unwrap()
                .into();
        let up = BTreeMap::from([("data".to_string(), "data-0123456789abcdef".to_string())]);
        assert_eq!(
            job_hash("base", 1, &section, &up),
            "dc52898a56c98e5b488ee6f4101ef05f20e4daefd9689d4dfda43d28806ad7c1"
        );
    }

    #[test]
    fn only_matches_numbers_and_strings() {
        assert!(matches_text(&Value::Integer(3), "3"));
        assert!(matches_text(&Value::Float(0.5), "0.5"));
        assert!(!matches_text(&Value::Float(0.5), "0.6"));
        assert!(matches_text(&Value::String("frozen".into()), "frozen"));
        assert!(matches_text(&Value::Boolean(true), "true"));
    }
}
