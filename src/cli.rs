//! Pieces of the command line shared by every subcommand that takes a configuration.

use crate::config::{Config, ConfigError, Preset};

/// `--preset NAME --set key=value ...`: how every command picks its configuration.
#[derive(clap::Args, Clone, Debug)]
pub struct ConfigArgs {
    /// Built-in preset to start from.
    #[arg(long, value_enum, default_value_t = Preset::Cpu)]
    pub preset: Preset,
    /// Override one config key, e.g. `--set env.grid=6` (repeatable; `tempo config keys` lists keys).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
}

impl ConfigArgs {
    /// The preset with the overrides applied and validated.
    pub fn resolve(&self) -> Result<Config, ConfigError> {
        Config::resolve(self.preset, &self.overrides)
    }
}
