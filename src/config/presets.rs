//! The three built-in presets (DESIGN.md, "Presets").
//!
//! `paper` is the paper's tables verbatim, each value citing its source. `cpu` keeps the paper's
//! environment rules and scales budgets to a 2-core machine; `ci` is the smallest setting at which
//! the paper's claims still hold. Departures from the paper are named in the comments.

use super::{Config, DataConfig, EnvConfig, ObsEncoding};
use serde::{Deserialize, Serialize};

/// A named starting point for a configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The paper's hyperparameters (far too slow for a laptop CPU; documents the paper's scale).
    Paper,
    /// The paper's environment with budgets for a 2-core CPU: the whole reproduction in about an hour.
    Cpu,
    /// The smallest settings at which every claim holds: the regression CI runs.
    Ci,
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(Preset::Paper),
            "cpu" => Ok(Preset::Cpu),
            "ci" => Ok(Preset::Ci),
            other => Err(format!(
                "unknown preset `{other}` (expected paper, cpu or ci)"
            )),
        }
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Preset::Paper => "paper",
            Preset::Cpu => "cpu",
            Preset::Ci => "ci",
        })
    }
}

pub(super) fn config(preset: Preset) -> Config {
    match preset {
        Preset::Paper => paper(),
        Preset::Cpu => cpu(),
        Preset::Ci => ci(),
    }
}

fn paper() -> Config {
    Config {
        env: EnvConfig {
            grid: 7,                 // App. A.1.2: G = 7
            colours: 8,              // App. A.1.2: O = 8
            walls: 4,                // App. A.1.2: W = 4
            max_steps: 100,          // App. A.1.2: T = 100
            obs: ObsEncoding::Paper, // App. A.1: one-hot G²(W+O+1) = 637
        },
        data: DataConfig {
            tasks: "pretrain".into(), // Table A1: the 16 pretraining tasks
            // Not stated in the paper (PAPER.md open question 1); public re-implementations use 10k.
            episodes_per_task: 10_000,
            star_episodes_per_task: 10_000, // not stated either; same as D
            epsilon: 0.0,                   // App. C.1.1: "ε = 0 by default"
            seed: 0, // not in the paper (10 base-model seeds, C.1.3, come from sweeps)
            trace_episodes: 16, // tempo's own: Foxglove traces of the first episodes
        },
    }
}

fn cpu() -> Config {
    let mut c = paper();
    // The paper's environment rules exactly; only budgets shrink.
    c.data.episodes_per_task = 10_000; // the expert is cheap; more data is the lever against overfitting
    c.data.star_episodes_per_task = 1_000;
    // D is slightly noisy so that D* (ε = 0) is "cleaner", as in App. C.4.4.
    c.data.epsilon = 0.05;
    c
}

fn ci() -> Config {
    let mut c = cpu();
    c.data.episodes_per_task = 500;
    c.data.star_episodes_per_task = 200;
    c.data.trace_episodes = 4;
    c
}
