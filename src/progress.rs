//! Progress bars for every long loop. They draw on stderr only when it is a terminal, so logs
//! and CI output stay clean; `TEMPO_NO_PROGRESS=1` hides them everywhere.

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::sync::Mutex;

/// The sweep scheduler's display while it shows its own bars (overall and per job): stage bars
/// join it as extra lines instead of fighting it for the terminal.
static HOST: Mutex<Option<MultiProgress>> = Mutex::new(None);

/// Makes every later [`bar`] a line of `multi`; `None` goes back to drawing on stderr.
pub fn host(multi: Option<MultiProgress>) {
    *HOST.lock().unwrap_or_else(|e| e.into_inner()) = multi;
}

/// A bar of `len` steps labelled `what`, with rate and ETA.
pub fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::with_draw_target(Some(len), target());
    pb.set_style(
        ProgressStyle::with_template(
            "{prefix:>12.bold} [{bar:30}] {pos}/{len} {per_sec} eta {eta} {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    pb.set_prefix(what.to_string());
    match HOST.lock().unwrap_or_else(|e| e.into_inner()).as_ref() {
        Some(multi) => multi.add(pb),
        None => pb,
    }
}

fn target() -> ProgressDrawTarget {
    if std::env::var_os("TEMPO_NO_PROGRESS").is_some() {
        ProgressDrawTarget::hidden()
    } else {
        ProgressDrawTarget::stderr()
    }
}
