//! `tempo report` and `tempo claims`: the analysis of a sweep store ([`crate::analysis`]).

use crate::analysis::claims::{self, Verdict};
use crate::analysis::report::write;
use crate::analysis::runs::Sweep;
use crate::analysis::table::Spread;
use anyhow::{Result, bail};
use std::path::{Path, PathBuf};

/// `tempo report results/NAME`.
#[derive(clap::Args, Clone, Debug)]
pub struct ReportArgs {
    /// The store, e.g. results/quick.
    pub store: PathBuf,
    /// How tables state the spread over seeds.
    #[arg(long, value_enum, default_value_t = Spread::Iqr)]
    pub spread: Spread,
}

/// `tempo claims results/NAME`.
#[derive(clap::Args, Clone, Debug)]
pub struct ClaimsArgs {
    /// The store, e.g. results/quick.
    pub store: PathBuf,
}

impl ReportArgs {
    /// Writes the report and prints the claims table and where the report is.
    pub fn run(&self) -> Result<()> {
        print!("{}", report(&self.store, self.spread)?);
        Ok(())
    }
}

impl ClaimsArgs {
    /// Prints the claims table; fails when any claim fails.
    pub fn run(&self) -> Result<()> {
        let sweep = Sweep::open(&self.store)?;
        let checks = claims::check(&sweep);
        print!("{}", claims::markdown(&checks));
        let failed: Vec<String> = checks
            .iter()
            .filter(|c| c.verdict == Verdict::Fail)
            .map(|c| format!("{} ({})", c.id, c.claim))
            .collect();
        if !failed.is_empty() {
            bail!("{} claim checks fail: {}", failed.len(), failed.join("; "));
        }
        Ok(())
    }
}

/// Writes `store`'s report; returns the claims table and the report's path as text.
pub fn report(store: &Path, spread: Spread) -> Result<String> {
    let sweep = Sweep::open(store)?;
    let w = write(&sweep, spread)?;
    let mut out = claims::markdown(&w.checks);
    for s in &w.skipped {
        out += &format!("figure not drawn: {s}\n");
    }
    out += &format!("report: {}\n", w.path.display());
    Ok(out)
}
