//! The three built-in presets (DESIGN.md, "Presets").
//!
//! `paper` is the paper's tables verbatim, each value citing its source. `cpu` keeps the paper's
//! environment rules and scales budgets to a 2-core machine; `ci` is the smallest setting at which
//! the paper's claims still hold. Departures from the paper are named in the comments.

use super::{
    BaseConfig, BaseMode, Config, ControlConfig, DataConfig, Embedder, EnvConfig, MetaConfig,
    ObsEncoding, ProbeConfig,
};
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
            grid: 7,        // App. A.1.2: G = 7
            colours: 8,     // App. A.1.2: O = 8
            walls: 4,       // App. A.1.2: W = 4
            max_steps: 100, // App. A.1.2: T = 100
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
        base: BaseConfig {
            obs: ObsEncoding::Paper, // App. A.1: one-hot G²(W+O+1) = 637
            layers: 6,               // Table A4: depth 6
            width: 256,              // Table A4: n_e 256
            heads: 4,                // Table A4: 4 heads of dimension 64
            mlp: 512,                // Table A4: MLP hidden 512, ReLU
            rel_buckets: 32,         // Table A16: relative positional encodings, 32 buckets
            abs_pos: false,          // Table A16: only relative attention biases
            init_scale: 0.1,         // Table A16: variance scaling 0.1
            prev_action: false,      // Eq. 5 conditions on o_{1:t} only (open question 6)
            obs_weight: 0.0,         // Table A4: λ searched over [0, 0.01]
            steps: 256_000,          // Table A4
            batch: 1024,             // Table A4
            lr: 3e-4,                // Table A4: AdamW, constant
            weight_decay: 0.03,      // Table A4
            grad_clip: 0.0,          // not in the paper
            val_fraction: 0.02,      // tempo's own: held-out D for validation NLL
            eval_every: 4000,
            patience: 0, // the paper trains a fixed budget
            eval_episodes: 1000,
            greedy: false,
            seed: 0,
        },
        probe: ProbeConfig {
            steps: 8000,       // Table A6
            batch: 512,        // Table A6
            lr: 1e-3,          // Table A6: AdamW, constant
            weight_decay: 0.0, // Table A6
            val_fraction: 0.2, // tempo's own: held-out split
            seed: 0,
        },
        control: ControlConfig {
            rank: 16,           // Table A7: low-rank (16) linear controller
            layers: vec![],     // Table A7: L/2
            steps: 3200,        // Table A7
            batch: 512,         // Table A7
            lr: 1e-3,           // Table A7
            weight_decay: 0.03, // Table A7
            eval_episodes: 1000,
            seed: 0,
        },
        meta: MetaConfig {
            kl_weight: 0.1,          // Table A9: α searched over [0, 0.05, 0.1, 0.17, 0.3, 0.5, 1]
            kl_warmup: 0,            // the paper uses none
            layer: 3,                // Table A9: L/2 of 6
            base: BaseMode::Frozen,  // §5: the base is frozen
            forced_switch: false,    // App. C.4.1 ablation off
            gumbel: false,           // App. C.6 uses it only for the grid rate–distortion sweep
            gumbel_temperature: 1.0, // not given
            n_z: 8,                  // Table A9
            encoder_hidden: 64,      // Table A9
            decoder_hidden: 32,      // Table A9
            switch_hidden: 32,       // not given (open question 3)
            n_h: 32,                 // Table A9: GRU n_h
            n_s: 32,                 // Table A9: sequence embedding n_s
            embedder: Embedder::Last, // open question 2: final-state pooling
            embedder_layers: 1,      // open question 2: L_emb not given
            obs_weight: 0.0,         // Table A9: λ = 0
            rank: 16,                // Table A9: low-rank (16) linear controller
            steps: 64_000,           // Table A9
            batch: 512,              // Table A9
            lr: 1e-3,                // Table A9
            weight_decay: 0.03,      // Table A9
            val_fraction: 0.1,       // tempo's own: held-out D* for the metrics
            tolerance: 2,            // tempo's own: boundary matching within ±2 steps
            trace_trajectories: 8,
            seed: 0,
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
    // Departures from the paper, chosen by measurement so a small model learns in minutes:
    // the egocentric view and the previous action as input (see README, "Presets").
    c.base.obs = ObsEncoding::Egocentric;
    c.base.prev_action = true;
    c.base.layers = 4;
    c.base.width = 64;
    c.base.mlp = 128; // 2 × width, as 512 = 2 × 256 in Table A4
    c.base.steps = 8000;
    c.base.batch = 64;
    // Measured: 2e-3 beats 1e-3 (ci: held-out accuracy 0.775 vs 0.725 after 3000 steps); at cpu,
    // 8000 steps reach held-out accuracy 0.774 and task-agnostic greedy success 0.48.
    c.base.lr = 2e-3;
    c.base.grad_clip = 1.0;
    c.base.eval_every = 500;
    c.base.patience = 6; // early stopping on validation NLL
    c.base.eval_episodes = 500;
    c.base.greedy = true; // arg-max rollouts: a task-blind imitator's sampling noise ends episodes
    c.probe.steps = 2000;
    // Table A7's 3200 steps at 1/8 of its batch (≈ 6 min per layer). Measured at L/2 against
    // 2000 steps: post-training success 0.010 vs 0.006, first unseen transition taken 143 vs 109
    // times in 500 episodes; lr 3e-3 instead of 1e-3 gave 0.008.
    c.control.steps = 3200;
    c.control.batch = 64;
    c.control.eval_episodes = 500;
    c.meta.layer = 2; // L/2 of 4
    c.meta.steps = 3000;
    c.meta.batch = 64;
    // With 1/170 of Table A9's budget, α > 0 from the first step keeps every code at the prior
    // (posterior collapse, measured at α ∈ {0.03, 0.05, 0.1} and lr up to 1e-2): the codes become
    // useful only after a few hundred free steps. So α is 0 for the first `kl_warmup` steps and
    // then ramps to its value, and the LR is 3e-3 (README: Metacontroller).
    c.meta.lr = 3e-3;
    c.meta.kl_warmup = 1000;
    c
}

fn ci() -> Config {
    let mut c = cpu();
    // A smaller grid (allowed for `ci`: the rules are the paper's, only G and W shrink), chosen by
    // measurement: on 5×5 with 2 walls a width-32 model reaches ~0.28 task-agnostic success in
    // 4000 steps (≈ 4 min on 2 cores), where 7×7 needs far longer.
    c.env.grid = 5;
    c.env.walls = 2;
    c.data.episodes_per_task = 2000;
    c.data.star_episodes_per_task = 500;
    c.data.trace_episodes = 4;
    c.base.width = 32;
    c.base.mlp = 64;
    c.base.steps = 4000;
    c.base.eval_every = 500;
    c.base.patience = 4;
    c.base.greedy = true;
    c.base.eval_episodes = 300;
    c.probe.steps = 500;
    c.control.steps = 500;
    c.control.eval_episodes = 200;
    // Measured on the ci base (α = 0.1, seed 0): 1500 steps with a 500-step warm-up reach
    // boundary F1 0.90; with α from the first step, or ramped from 0 without the free phase,
    // every code stays at the prior.
    c.meta.steps = 1500;
    c.meta.kl_warmup = 500;
    c
}
