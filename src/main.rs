//! The `tempo` command line: parses arguments and calls the library.

use anyhow::Result;
use clap::{Parser, Subcommand};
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
}

#[derive(Subcommand)]
enum ConfigCmd {
    /// Print the resolved configuration as TOML.
    Show(ConfigArgs),
    /// List every key that `--set` accepts, with its value.
    Keys(ConfigArgs),
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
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
    }
    Ok(())
}
