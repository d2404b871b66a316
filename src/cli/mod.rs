//! The `tempo` command line: parses arguments and calls the library.
//!
//! Every pipeline stage is a subcommand of the same shape, made from the registry
//! ([`stage`]): `tempo STAGE [--preset P] [--set k=v]… [--UPSTREAM DIR]… --out DIR`. The other
//! subcommands look at files (`inspect`, `env show`, `config`), run sweeps ([`sweep`]) or
//! measure throughput (`bench`).

mod report;
mod stage;
pub mod sweep;

use crate::config::{ConfigError, Preset};
use crate::env::EnvKind;
use crate::stages::{Config, Registry};
use anyhow::{Context, Result};
use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// `--preset NAME --set key=value ...`: how every command picks its configuration.
#[derive(clap::Args, Clone, Debug)]
pub struct ConfigArgs {
    /// Built-in preset to start from.
    #[arg(long, value_enum, default_value_t = Preset::Cpu)]
    pub preset: Preset,
    /// The environment: `grid` (gridworld-pinpad) or `ant` (ant-pinpad, with the ant's
    /// preset values; docs/presets.md).
    #[arg(long, value_enum, default_value_t = EnvKind::Grid)]
    pub env: EnvKind,
    /// Override one config key, e.g. `--set env.grid=6` (repeatable; `tempo config keys` lists keys).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
}

impl ConfigArgs {
    /// The preset with the overrides applied and validated.
    pub fn resolve(&self) -> Result<Config, ConfigError> {
        Config::resolve(self.preset, self.env, &self.overrides)
    }
}

/// Reproduce and extend "Emergent temporal abstractions in autoregressive models enable
/// hierarchical RL": expert data, base models, probes, controllers, metacontrollers, sweeps.
#[derive(Parser)]
#[command(name = "tempo", version, about, long_about = None, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Summarise a dataset file written by `tempo data`, or print the β/z traces of a
    /// `tempo meta` run (switches against the true subgoal changes, codes per segment).
    Inspect {
        /// A D.mcap or Dstar.mcap file, or a metacontroller's traces.mcap.
        file: PathBuf,
    },
    /// Look at the environment.
    #[command(subcommand)]
    Env(EnvCmd),
    /// Show the resolved configuration or list its keys.
    #[command(subcommand)]
    Config(ConfigCmd),
    /// Show a sweep's runs and jobs (and how many are done) without running anything.
    Plan(sweep::PlanArgs),
    /// Run a sweep's unfinished jobs on this machine (resumes where it stopped).
    Run(sweep::RunArgs),
    /// Where every job of a sweep's store stands.
    Status(sweep::StatusArgs),
    /// Run a sweep on Slurm: one sbatch array per DAG level and stage.
    Submit(sweep::SubmitArgs),
    /// Run one job of a store (what each Slurm array task calls).
    Worker(sweep::WorkerArgs),
    /// Write a store's REPORT.md: tables per condition, SVG figures, the claims table.
    Report(report::ReportArgs),
    /// Check the paper's claims C1–C6 on a store; exits non-zero when one fails.
    Claims(report::ClaimsArgs),
    /// Measure throughput (prints numbers; nothing is asserted).
    #[command(subcommand)]
    Bench(BenchCmd),
}

#[derive(Subcommand)]
enum EnvCmd {
    /// Print one episode of the expert as a text grid, step by step.
    Show {
        #[command(flatten)]
        config: ConfigArgs,
        /// Task as colours, e.g. 0-1-2-3-4-5-6-7-0-1-2-3 [default: the first of data.tasks].
        #[arg(long)]
        task: Option<String>,
        /// Seed of the layout and of the expert's choices.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Expert noise ε [default: 0, the D* expert].
        #[arg(long, default_value_t = 0.0)]
        epsilon: f64,
    },
}

#[derive(Subcommand)]
enum ConfigCmd {
    /// Print the resolved configuration as TOML.
    Show(ConfigArgs),
    /// List every key that `--set` accepts: its value, doc line and valid range.
    Keys(ConfigArgs),
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Batched env steps per second on one thread and on all, and dataset generation time.
    Env {
        #[command(flatten)]
        config: ConfigArgs,
        /// Episodes stepped together.
        #[arg(long, default_value_t = 256)]
        batch: usize,
        /// Batched steps to time.
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        /// Skip timing the generation of D and D* (minutes for the ant).
        #[arg(long)]
        no_datasets: bool,
        /// Also time MuJoCo's Ant-v5 in the same run (benches/mujoco_ant.py; needs the
        /// `mujoco` and `gymnasium` Python packages).
        #[arg(long)]
        mujoco: bool,
    },
}

/// Ctrl-C once: running work checkpoints and stops (the next run resumes it); twice: exit at once.
pub fn stop_flag() -> Result<Arc<AtomicBool>> {
    stop_flag_then(|| {})
}

/// [`stop_flag`], running `last` before the second Ctrl-C exits (a sweep refreshes its index).
pub fn stop_flag_then(last: impl Fn() + Send + 'static) -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let presses = AtomicUsize::new(0);
    let flag = stop.clone();
    ctrlc::set_handler(move || {
        if presses.fetch_add(1, Ordering::SeqCst) > 0 {
            crate::sweep::child::interrupt_children();
            last();
            eprintln!("stopped; unfinished work resumes next time");
            std::process::exit(130);
        }
        eprintln!("stopping: running work checkpoints and stops (Ctrl-C again to exit now)");
        flag.store(true, Ordering::SeqCst);
    })
    .context("cannot install the Ctrl-C handler")?;
    Ok(stop)
}

/// Parses the command line and runs it.
pub fn main() -> Result<()> {
    let registry = Registry::standard();
    let mut cmd = Cli::command();
    // The stages first, in pipeline order, then the other commands in declaration order.
    let others: Vec<String> = cmd
        .get_subcommands()
        .map(|c| c.get_name().to_string())
        .collect();
    for (i, name) in others.iter().enumerate() {
        cmd = cmd.mut_subcommand(name, |c| c.display_order(100 + i));
    }
    for (i, s) in registry.stages().enumerate() {
        cmd = cmd.subcommand(stage::command(s).display_order(i));
    }
    let matches = cmd.get_matches();
    if let Some((name, sub)) = matches.subcommand()
        && let Some(s) = registry.get(name)
    {
        return stage::run(&registry, s, sub);
    }
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    match cli.command {
        Command::Inspect { file } => inspect(&file),
        Command::Env(EnvCmd::Show {
            config,
            task,
            seed,
            epsilon,
        }) => {
            let resolved = config.resolve()?;
            let rules = resolved.env.rules();
            let spec = task.as_deref().unwrap_or(&resolved.data.tasks);
            let task = rules
                .tasks(spec)
                .map_err(anyhow::Error::msg)
                .with_context(|| {
                    if task.is_some() {
                        "--task"
                    } else {
                        "data.tasks"
                    }
                })?
                .remove(0);
            anyhow::ensure!(
                (0.0..1.0).contains(&epsilon),
                "--epsilon must be in [0, 1), got {epsilon}"
            );
            print!("{}", rules.episode_text(task, seed, epsilon)?);
            Ok(())
        }
        Command::Config(ConfigCmd::Show(args)) => {
            print!("{}", args.resolve()?);
            Ok(())
        }
        Command::Config(ConfigCmd::Keys(args)) => {
            let config = args.resolve()?;
            for key in config.keys() {
                let doc = Config::key_doc(&key);
                let range = doc
                    .and_then(|d| d.range)
                    .map_or(String::new(), |r| format!(" [{r}]"));
                println!("{key} = {}{range}", config.get(&key)?);
                if let Some(d) = doc {
                    println!("    {}", d.doc_line());
                }
            }
            Ok(())
        }
        Command::Plan(args) => args.run(),
        Command::Run(args) => args.run(),
        Command::Status(args) => args.run(),
        Command::Submit(args) => args.run(),
        Command::Worker(args) => args.run(),
        Command::Report(args) => args.run(),
        Command::Claims(args) => args.run(),
        Command::Bench(BenchCmd::Env {
            config,
            batch,
            steps,
            no_datasets,
            mujoco,
        }) => crate::bench::env::run(&config.resolve()?, batch, steps, !no_datasets, mujoco),
    }
}

/// `tempo inspect FILE`: a metacontroller's traces, or a dataset's summary.
fn inspect(file: &std::path::Path) -> Result<()> {
    if let Some(traces) = crate::stages::meta::traces::read_traces(file)? {
        traces.iter().for_each(|t| print!("{}", t.render()));
        return Ok(());
    }
    let d = crate::data::read_mcap(file)?;
    println!(
        "{}",
        crate::data::DatasetSummary::of(&d, 0.0, std::fs::metadata(file)?.len())
    );
    Ok(())
}
