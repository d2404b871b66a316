//! The Slurm backend ("schedule" on a cluster): `tempo submit` turns the unfinished part of a plan
//! into sbatch job arrays, one per (DAG level, stage), each task running `tempo worker --job ID`
//! on the same store over a shared filesystem.
//!
//! Arrays are chained with `--dependency=afterany` on every array of a lower level, not
//! `afterok`: with `afterok` one failed dataset would leave every later array pending forever.
//! Instead each worker checks that its upstream jobs are done and records itself as skipped if
//! not, which keeps the same failure isolation as the local scheduler. The store's locks make a
//! resubmitted or duplicated task harmless. A last one-task job runs `tempo status` after every
//! array has ended, which refreshes the run index once instead of once per task.

use super::plan::Plan;
use super::spec::{Resources, SlurmSpec};
use super::store::Store;
use crate::stages::Registry;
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

/// Writes the array scripts for every unfinished job and (unless dry-run) submits them in order,
/// followed by one task that refreshes the index.
pub fn submit(
    plan: &Plan,
    store: &Store,
    registry: &Registry,
    slurm: &SlurmSpec,
    opts: &SubmitOptions,
) -> Result<Submission> {
    // Absolute paths: array tasks may start in another directory, on another node.
    let root = std::path::absolute(store.root())?;
    let dir = root.join("tmp/slurm");
    std::fs::create_dir_all(dir.join("logs"))?;
    let mut arrays: Vec<Array> = Vec::new();
    let to_run = store.to_run(plan);
    for (i, job) in plan.jobs.iter().enumerate() {
        if !to_run[i] {
            continue;
        }
        store.save_spec(&plan.spec(i, registry)?)?;
        match arrays
            .iter_mut()
            .find(|a| a.level == job.level && a.stage == job.stage())
        {
            Some(a) => a.jobs.push(job.id.clone()),
            None => arrays.push(Array {
                level: job.level,
                stage: job.stage().to_string(),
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
        arrays[i].slurm_id = Some(sbatch(&arrays[i].script, &after)?);
    }
    if arrays.is_empty() {
        return Ok(Submission {
            arrays,
            index_job: None,
        });
    }
    // One last task refreshes the index once every array has ended, however they ended.
    let res = slurm.default.merged(&Resources {
        cpus: Some(1),
        ..Resources::default()
    });
    let mut text = String::from("#!/bin/bash\n");
    text += &directives(
        &res,
        &format!("tempo-{}-index", plan.name),
        &root.join("tmp/slurm/logs/index-%j.out"),
    );
    text += &format!(
        "exec {} status {}\n",
        quote(&opts.tempo.display().to_string()),
        quote(&root.display().to_string())
    );
    let script = dir.join("index.sbatch");
    std::fs::write(&script, text)?;
    let index_job = if opts.dry_run {
        None
    } else {
        let all: Vec<&str> = arrays
            .iter()
            .filter_map(|a| a.slurm_id.as_deref())
            .collect();
        Some(sbatch(&script, &all)?)
    };
    Ok(Submission { arrays, index_job })
}

/// What `submit` queued.
#[derive(Clone, Debug)]
pub struct Submission {
    /// The job arrays, in level order.
    pub arrays: Vec<Array>,
    /// The Slurm id of the final index refresh.
    pub index_job: Option<String>,
}

/// Submits a script after the given Slurm jobs (whatever their end) and returns its job id.
fn sbatch(script: &Path, after: &[&str]) -> Result<String> {
    let mut cmd = Command::new("sbatch");
    cmd.arg("--parsable");
    if !after.is_empty() {
        cmd.arg(format!("--dependency=afterany:{}", after.join(":")));
    }
    cmd.arg(script);
    let out = cmd
        .output()
        .context("cannot run sbatch (is Slurm installed and on PATH?)")?;
    if !out.status.success() {
        bail!(
            "sbatch {} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    // `--parsable` prints `ID` or `ID;CLUSTER`.
    let id = text.trim().split(';').next().unwrap_or("").to_string();
    if id.is_empty() {
        bail!("sbatch printed no job id for {}", script.display());
    }
    Ok(id)
}

fn script_text(
    plan: &Plan,
    array: &Array,
    slurm: &SlurmSpec,
    store: &Path,
    list: &Path,
    opts: &SubmitOptions,
) -> String {
    let mut s = String::from("#!/bin/bash\n");
    s += &format!("#SBATCH --array=0-{}\n", array.jobs.len() - 1);
    s += &directives(
        &slurm.for_stage(&array.stage),
        &format!("tempo-{}-{}-L{}", plan.name, array.stage, array.level),
        &store.join(format!(
            "tmp/slurm/logs/L{}-{}-%A_%a.out",
            array.level, array.stage
        )),
    );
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

/// The `#SBATCH` lines of a job: its name, log file and resources.
fn directives(res: &Resources, name: &str, output: &Path) -> String {
    let mut lines = vec![
        format!("--job-name={name}"),
        format!("--output={}", output.display()),
        format!("--cpus-per-task={}", res.cpus.unwrap_or(1)),
    ];
    lines.extend(res.mem.as_ref().map(|m| format!("--mem={m}")));
    lines.extend(res.time.as_ref().map(|t| format!("--time={t}")));
    lines.extend(res.partition.as_ref().map(|p| format!("--partition={p}")));
    lines.extend(
        res.gpus
            .filter(|&g| g > 0)
            .map(|g| format!("--gres=gpu:{g}")),
    );
    lines.extend(res.extra.iter().cloned());
    lines.iter().map(|l| format!("#SBATCH {l}\n")).collect()
}

/// Single-quotes a word for bash.
fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

/// Waits until none of the submitted jobs is pending or running.
pub fn wait(submission: &Submission) -> Result<()> {
    let ids: Vec<&str> = submission
        .arrays
        .iter()
        .filter_map(|a| a.slurm_id.as_deref())
        .chain(submission.index_job.as_deref())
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
