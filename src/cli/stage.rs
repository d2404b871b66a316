//! `tempo STAGE … --out DIR`: one subcommand per registered stage, all of one shape, running the
//! stage as a job of its own (the same [`JobContext`] a sweep gives it: log, threads, Ctrl-C).
//!
//! The run folder `DIR` gets the resolved `config.toml` at the start and `summary.json` (the
//! stage's metrics) at the end; a folder holding a summary is a finished run and is refused, so
//! no result is overwritten. An unfinished run in `DIR` resumes where its checkpoints allow, but
//! only with the configuration it started with. Each upstream folder (`--data DIR`, `--base DIR`)
//! must be a finished run of that stage made with this configuration's sections. A second
//! command writing the same `DIR` at once is refused (`DIR/.lock`).

use super::{ConfigArgs, stop_flag};
use crate::job::JobContext;
use crate::stages::{Config, Registry, SUMMARY, Stage, write_summary};
use anyhow::{Context, Result, bail};
use clap::{Arg, ArgMatches, Args, Command, FromArgMatches};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The subcommand of `stage`.
pub fn command(stage: &dyn Stage) -> Command {
    let mut cmd = ConfigArgs::augment_args(Command::new(stage.name())).about(stage.about());
    for input in stage.inputs() {
        cmd = cmd.arg(
            Arg::new(*input)
                .long(*input)
                .value_name("DIR")
                .value_parser(clap::value_parser!(PathBuf))
                .help(format!("A finished `tempo {input}` run (its folder)")),
        );
    }
    cmd.arg(
        Arg::new("out")
            .long("out")
            .value_name("DIR")
            .required(true)
            .value_parser(clap::value_parser!(PathBuf))
            .help("Run folder: config.toml, summary.json and the stage's artifacts"),
    )
}

/// Runs `stage` from its parsed subcommand.
pub fn run(registry: &Registry, stage: &dyn Stage, m: &ArgMatches) -> Result<()> {
    let config = ConfigArgs::from_arg_matches(m)?.resolve()?;
    let out = m.get_one::<PathBuf>("out").expect("--out is required");
    let mut upstream = BTreeMap::new();
    for name in stage.upstream(&config) {
        let Some(dir) = m.get_one::<PathBuf>(name) else {
            bail!(
                "`tempo {}` needs --{name} DIR (a finished `tempo {name}` run) with this configuration",
                stage.name()
            );
        };
        check_finished(registry, name, dir)?;
        check_same_config(registry, name, dir, &config)
            .with_context(|| format!("--{name} {}", dir.display()))?;
        upstream.insert(name.to_string(), dir.clone());
    }
    if let Some(why) = crate::sweep::exec::too_big(stage, &config) {
        bail!("`tempo {}` {why}", stage.name());
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let _lock = crate::fsio::lock_folder(out)?;
    prepare(registry, stage, out, &config)?;
    let job = JobContext::new(
        stage.name(),
        out,
        upstream,
        rayon::current_num_threads(),
        stop_flag()?,
    )?
    .echoing();
    let metrics = stage.run(&config, &job)?;
    write_summary(out, &metrics)?;
    println!("{}", serde_json::to_string_pretty(&metrics)?);
    eprintln!("wrote {}", out.display());
    Ok(())
}

/// An upstream folder must hold a finished run of that stage: its summary and its outputs.
fn check_finished(registry: &Registry, stage: &str, dir: &Path) -> Result<()> {
    let outputs = registry.get(stage).map_or(&[][..], |s| s.outputs());
    if let Some(missing) = [SUMMARY]
        .iter()
        .chain(outputs)
        .find(|f| !dir.join(f).is_file())
    {
        bail!(
            "--{stage} {}: not a finished `tempo {stage}` run (no {missing} there)",
            dir.display()
        );
    }
    Ok(())
}

/// Refuses a finished run in `out`, and an unfinished one made with another configuration;
/// then records the configuration as `out/config.toml`.
fn prepare(registry: &Registry, stage: &dyn Stage, out: &Path, config: &Config) -> Result<()> {
    let summary = out.join(SUMMARY);
    if summary.exists() {
        bail!(
            "{} already holds a finished run ({}): choose another --out or remove it",
            out.display(),
            summary.display()
        );
    }
    if out.join("config.toml").exists() {
        check_same_config(registry, stage.name(), out, config).with_context(|| {
            format!(
                "{} holds an unfinished run of another configuration: resume it with that \
                 configuration, or choose another --out",
                out.display()
            )
        })?;
    }
    crate::fsio::write_atomic(&out.join("config.toml"), config.to_toml().as_bytes())
}

/// The configuration recorded in `dir/config.toml` must agree with `config` on everything the
/// job `stage` of that folder depends on: its section and its upstream stages', recursively.
fn check_same_config(registry: &Registry, stage: &str, dir: &Path, config: &Config) -> Result<()> {
    let path = dir.join("config.toml");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let stored = Config::from_stored(&text, config)
        .with_context(|| format!("{} is not a configuration of this tempo", path.display()))?;
    let mut differences = Vec::new();
    let mut todo = vec![stage];
    let mut seen = Vec::new();
    while let Some(name) = todo.pop() {
        if seen.contains(&name) {
            continue;
        }
        seen.push(name);
        let s = registry
            .get(name)
            .with_context(|| format!("no stage `{name}`"))?;
        diff(
            "",
            &s.section(&stored),
            &s.section(config),
            &mut differences,
        );
        todo.extend(s.upstream(config));
    }
    if differences.is_empty() {
        return Ok(());
    }
    differences.sort();
    differences.dedup();
    bail!(
        "made with another configuration: {} (pass the --preset/--set it was made with)",
        differences.join(", ")
    )
}

/// Appends `key = there → here` for every leaf where `there` and `here` differ.
fn diff(prefix: &str, there: &toml::Value, here: &toml::Value, out: &mut Vec<String>) {
    match (there, here) {
        (toml::Value::Table(a), toml::Value::Table(b)) => {
            for (k, v) in b {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                match a.get(k) {
                    Some(w) => diff(&key, w, v, out),
                    None => out.push(format!("{key} (not there)")),
                }
            }
        }
        (a, b) if a != b => out.push(format!("{prefix} = {a} there, {b} here")),
        _ => {}
    }
}
