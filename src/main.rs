//! The `tempo` command line: parses arguments and calls the library.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::{Path, PathBuf};
use tempo::cli::ConfigArgs;

/// Reproduce and extend "Emergent temporal abstractions in autoregressive models enable
/// hierarchical RL": expert data, base models, metacontrollers, internal RL, sweeps.
#[derive(Parser)]
#[command(name = "tempo", version, about, long_about = None, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate the expert datasets D and D* as MCAP files.
    Data {
        #[command(flatten)]
        config: ConfigArgs,
        /// Folder to write D.mcap, Dstar.mcap, config.toml and summary.json into
        /// [default: data/PRESET].
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Summarise a dataset file written by `tempo data`, or print the β/z traces of a
    /// `tempo meta train` run (switches against the true subgoal changes, codes per segment).
    Inspect {
        /// A D.mcap or Dstar.mcap file, or a metacontroller's traces.mcap.
        file: PathBuf,
    },
    /// Pretrain the base model on D and measure it in the environment.
    #[command(subcommand)]
    Base(BaseCmd),
    /// Linear probes of the subgoal from every layer of a trained base model (Fig. 3).
    Probe(LaterStageArgs),
    /// Supervised per-subgoal controllers at chosen layers, switched in ground-truth order on the
    /// post-training task (Fig. 4).
    Control(LaterStageArgs),
    /// Train the metacontroller on D* through the base (frozen or co-trained) and measure its
    /// switching: rate, distortion, switches, boundary F1, code reuse (§5, Fig. 6–7).
    #[command(subcommand)]
    Meta(MetaCmd),
    /// Look at the environment.
    #[command(subcommand)]
    Env(EnvCmd),
    /// Show the resolved configuration or list its keys.
    #[command(subcommand)]
    Config(ConfigCmd),
    /// Show a sweep's runs and jobs (and how many are done) without running anything.
    Plan(tempo::sweep::PlanArgs),
    /// Run a sweep's unfinished jobs on this machine (resumes where it stopped).
    Run(tempo::sweep::RunArgs),
    /// Where every job of a sweep's store stands.
    Status(tempo::sweep::StatusArgs),
    /// Run a sweep on Slurm: one sbatch array per DAG level and stage.
    Submit(tempo::sweep::SubmitArgs),
    /// Run one job of a store (what each Slurm array task calls).
    Worker(tempo::sweep::WorkerArgs),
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
enum BaseCmd {
    /// Train on DATA/D.mcap, writing metrics, checkpoints and weights into OUT (resumes there).
    Train {
        #[command(flatten)]
        config: ConfigArgs,
        /// Folder written by `tempo data`.
        #[arg(long)]
        data: PathBuf,
        /// Run folder.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum MetaCmd {
    /// Train and measure; writes summary.json, metrics.jsonl, meta.safetensors, traces.mcap.
    Train(LaterStageArgs),
}

/// Arguments of the stages that read a trained base model and D*.
#[derive(clap::Args)]
struct LaterStageArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Folder written by `tempo base train` (its config must match --preset/--set).
    #[arg(long)]
    base: PathBuf,
    /// Folder written by `tempo data`.
    #[arg(long)]
    data: PathBuf,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Subcommand)]
enum ConfigCmd {
    /// Print the resolved configuration as TOML.
    Show(ConfigArgs),
    /// List every key that `--set` accepts, with its value.
    Keys(ConfigArgs),
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Batched env steps per second on one core, and dataset generation time.
    Env {
        #[command(flatten)]
        config: ConfigArgs,
        /// Episodes stepped together.
        #[arg(long, default_value_t = 256)]
        batch: usize,
        /// Batched steps to time.
        #[arg(long, default_value_t = 2000)]
        steps: usize,
    },
}

/// Resolves a stage command's configuration and prepares its run folder `out`: refuses one that
/// holds a finished run (its summary.json), so no result is overwritten, and records the
/// resolved configuration as `out/config.toml`.
fn run_dir(config: &ConfigArgs, out: &Path) -> Result<tempo::config::Config> {
    let resolved = config.resolve()?;
    let summary = out.join("summary.json");
    anyhow::ensure!(
        !summary.exists(),
        "{} already holds a finished run ({}): choose another --out or remove it",
        out.display(),
        summary.display()
    );
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    tempo::fsio::write_atomic(&out.join("config.toml"), resolved.to_toml().as_bytes())?;
    Ok(resolved)
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Data { config, out } => {
            let resolved = config.resolve()?;
            let dir = out.unwrap_or_else(|| PathBuf::from("data").join(config.preset.to_string()));
            let summary = tempo::data::run_stage(&resolved, &dir)?;
            std::fs::write(dir.join("config.toml"), resolved.to_toml())?;
            std::fs::write(
                dir.join("summary.json"),
                serde_json::to_string_pretty(&summary)?,
            )?;
            println!("wrote {}", dir.display());
            println!("{}\n{}", summary.d, summary.d_star);
        }
        Command::Inspect { file } => {
            if let Some(traces) = tempo::meta::stage::read_traces(&file)? {
                traces.iter().for_each(|t| print!("{}", t.render()));
                return Ok(());
            }
            let d = tempo::data::read_mcap(&file)?;
            println!(
                "{}",
                tempo::data::generate::DatasetSummary::of(&d, 0.0, std::fs::metadata(&file)?.len())
            );
        }
        Command::Base(BaseCmd::Train { config, data, out }) => {
            let resolved = run_dir(&config, &out)?;
            let r = tempo::model::stage::run_stage(&resolved, &data, &out)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
        }
        Command::Probe(a) => {
            let resolved = run_dir(&a.config, &a.out)?;
            let r = tempo::probe::run_stage(&resolved, &a.base, &a.data, &a.out)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
        }
        Command::Control(a) => {
            let resolved = run_dir(&a.config, &a.out)?;
            let r = tempo::probe::control::run_stage(&resolved, &a.base, &a.data, &a.out)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
        }
        Command::Meta(MetaCmd::Train(a)) => {
            let resolved = run_dir(&a.config, &a.out)?;
            let r = tempo::meta::stage::run_stage(&resolved, &a.base, &a.data, &a.out)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
        }
        Command::Env(EnvCmd::Show {
            config,
            task,
            seed,
            epsilon,
        }) => {
            let resolved = config.resolve()?;
            let rules = resolved.env.rules();
            let task = match task {
                Some(text) => rules
                    .tasks(&text)
                    .map_err(anyhow::Error::msg)
                    .context("--task")?
                    .remove(0),
                None => rules
                    .tasks(&resolved.data.tasks)
                    .map_err(anyhow::Error::msg)?
                    .remove(0),
            };
            anyhow::ensure!(
                (0.0..1.0).contains(&epsilon),
                "--epsilon must be in [0, 1), got {epsilon}"
            );
            print!("{}", rules.episode_text(task, seed, epsilon)?);
        }
        Command::Config(ConfigCmd::Show(args)) => print!("{}", args.resolve()?),
        Command::Config(ConfigCmd::Keys(args)) => {
            let config = args.resolve()?;
            for key in config.keys() {
                println!("{key} = {}", config.get(&key)?);
            }
        }
        Command::Plan(args) => args.run()?,
        Command::Run(args) => args.run()?,
        Command::Status(args) => args.run()?,
        Command::Submit(args) => args.run()?,
        Command::Worker(args) => args.run()?,
        Command::Bench(BenchCmd::Env {
            config,
            batch,
            steps,
        }) => tempo::bench::env::run(&config.resolve()?, batch, steps)?,
    }
    Ok(())
}
