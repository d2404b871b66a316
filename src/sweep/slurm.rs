//! The Slurm backend ("schedule" on a cluster): `tempo submit` turns the unfinished part of a plan
//! into sbatch job arrays, one per (DAG level, stage), each task running `tempo worker --job ID`
//! on the same store over a shared filesystem.
//!
//! Arrays are chained with `--dependency=afterany` on every array of a lower level, not
//! `afterok`: with `afterok` one failed dataset would leave every later array pending forever.
//! Instead each worker checks that its upstream jobs are done and records itself as skipped if
//! not, which keeps the same failure isolation as the local scheduler. The store's locks make a
//! resubmitted or duplicated task harmless.

use super::plan::Plan;
use super::spec::SlurmSpec;
use super::store::Store;
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// One sbatch array: the jobs of one stage at one DAG level.
#[derive(Clone, Debug)]
pub struct Array {
    /// DAG level of its jobs.
    pub level: usize,
    /// Their stage.
    pub stage: String,
    /// Their ids, one per array task.
    pub jobs: Vec<String>,
    /// The script written for it.
    pub script: PathBuf,
    /// The Slurm job id, once submitted.
    pub slurm_id: Option<String>,
}

/// Settings of `tempo submit`.
#[derive(Clone, Debug)]
pub struct SubmitOptions {
    /// Extra attempts inside each array task.
    pub retries: usize,
    /// Write the scripts but do not call sbatch.
    pub dry_run: bool,
    /// The `tempo` binary the tasks run (must be reachable from the compute nodes).
    pub tempo: PathBuf,
}

/// Writes the array scripts for every unfinished job and (unless dry-run) submits them in order.
pub fn submit(
    plan: &Plan,
    store: &Store,
    slurm: &SlurmSpec,
    opts: &SubmitOptions,
) -> Result<Vec<Array>> {
    // Absolute paths: array tasks may start in another directory, on another node.
    let root = std::path::absolute(store.root())?;
    let dir = root.join("tmp/slurm");
    std::fs::create_dir_all(dir.join("logs"))?;
    let mut arrays: Vec<Array> = Vec::new();
    for job in plan.jobs.iter().filter(|j| !store.is_done(&j.id)) {
        match arrays
            .iter_mut()
            .find(|a| a.level == job.level && a.stage == job.stage)
        {
            Some(a) => a.jobs.push(job.id.clone()),
            None => arrays.push(Array {
                level: job.level,
                stage: job.stage.clone(),
                jobs: vec![job.id.clone()],
                script: PathBuf::new(),
                slurm_id: None,
            }),
        }
    }
    arrays.sort_by_key(|a| a.level);
    for i in 0..arrays.len() {
        let base = format!("L{}-{}", arrays[i].level, arrays[i].stage);
        let list = dir.join(format!("{base}.jobs"));
        std::fs::write(&list, arrays[i].jobs.join("\n") + "\n")?;
        let script = dir.join(format!("{base}.sbatch"));
        std::fs::write(
            &script,
            script_text(plan, &arrays[i], slurm, &root, &list, opts),
        )?;
        arrays[i].script = script;
        if opts.dry_run {
            continue;
        }
        let after: Vec<&str> = arrays[..i]
            .iter()
            .filter(|a| a.level < arrays[i].level)
            .filter_map(|a| a.slurm_id.as_deref())
            .collect();
        let mut cmd = Command::new("sbatch");
        cmd.arg("--parsable");
        if !after.is_empty() {
            cmd.arg(format!("--dependency=afterany:{}", after.join(":")));
        }
        cmd.arg(&arrays[i].script);
        let out = cmd
            .output()
            .context("cannot run sbatch (is Slurm installed and on PATH?)")?;
        if !out.status.success() {
            bail!(
                "sbatch {} failed: {}",
                arrays[i].script.display(),
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        let text = String::from_utf8_lossy(&out.stdout);
        // `--parsable` prints `ID` or `ID;CLUSTER`.
        let id = text.trim().split(';').next().unwrap_or("").to_string();
        if id.is_empty() {
            bail!(
                "sbatch printed no job id for {}",
                arrays[i].script.display()
            );
        }
        arrays[i].slurm_id = Some(id);
    }
    Ok(arrays)
}

fn script_text(
    plan: &Plan,
    array: &Array,
    slurm: &SlurmSpec,
    store: &Path,
    list: &Path,
    opts: &SubmitOptions,
) -> String {
    let res = slurm.for_stage(&array.stage);
    let mut s = String::from("#!/bin/bash\n");
    let mut directive = |line: String| s.push_str(&format!("#SBATCH {line}\n"));
    directive(format!(
        "--job-name=tempo-{}-{}-L{}",
        plan.name, array.stage, array.level
    ));
    directive(format!("--array=0-{}", array.jobs.len() - 1));
    directive(format!(
        "--output={}",
        store
            .join(format!(
                "tmp/slurm/logs/L{}-{}-%A_%a.out",
                array.level, array.stage
            ))
            .display()
    ));
    directive(format!("--cpus-per-task={}", res.cpus.unwrap_or(1)));
    if let Some(m) = &res.mem {
        directive(format!("--mem={m}"));
    }
    if let Some(t) = &res.time {
        directive(format!("--time={t}"));
    }
    if let Some(p) = &res.partition {
        directive(format!("--partition={p}"));
    }
    if let Some(g) = res.gpus.filter(|&g| g > 0) {
        directive(format!("--gres=gpu:{g}"));
    }
    for e in &res.extra {
        directive(e.clone());
    }
    s.push_str("set -euo pipefail\n");
    s.push_str(&format!(
        "JOB=$(sed -n \"$((SLURM_ARRAY_TASK_ID + 1))p\" {})\n",
        quote(&list.display().to_string())
    ));
    s.push_str(&format!(
        "exec {} worker --store {} --job \"$JOB\" --threads \"${{SLURM_CPUS_PER_TASK:-1}}\" --retries {}\n",
        quote(&opts.tempo.display().to_string()),
        quote(&store.display().to_string()),
        opts.retries
    ));
    s
}

/// Single-quotes a word for bash.
fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

/// Waits until none of the submitted arrays is pending or running.
pub fn wait(arrays: &[Array]) -> Result<()> {
    let ids: Vec<&str> = arrays
        .iter()
        .filter_map(|a| a.slurm_id.as_deref())
        .collect();
    if ids.is_empty() {
        return Ok(());
    }
    loop {
        let out = Command::new("squeue")
            .args(["-h", "-o", "%i", "-j", &ids.join(",")])
            .output()
            .context("cannot run squeue")?;
        // squeue errors once every listed job has left the queue ("Invalid job id").
        if !out.status.success() || out.stdout.iter().all(u8::is_ascii_whitespace) {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}
