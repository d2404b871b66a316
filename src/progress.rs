//! Progress bars for every long loop. They draw on stderr only when it is a terminal, so logs
//! and CI output stay clean; `TEMPO_NO_PROGRESS=1` hides them everywhere. A job that `tempo run`
//! executes as a child process (`TEMPO_PROGRESS_LINES=1`) writes each redraw of its bars as one
//! [`MARK`]ed line on stderr instead, which the scheduler shows beside the job.

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle, TermLike};
use std::sync::Mutex;

/// The environment variable that turns bars into [`MARK`]ed lines.
pub const LINES_ENV: &str = "TEMPO_PROGRESS_LINES";
/// The start of a progress line on a child job's stderr.
pub const MARK: &str = "\u{1e}progress ";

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
    } else if std::env::var_os(LINES_ENV).is_some() {
        ProgressDrawTarget::term_like_with_hz(Box::new(Lines), 2)
    } else {
        ProgressDrawTarget::stderr()
    }
}

/// A "terminal" that writes each drawn line as a [`MARK`]ed line on stderr and ignores cursor
/// moves.
#[derive(Debug)]
struct Lines;

impl TermLike for Lines {
    fn width(&self) -> u16 {
        100
    }
    fn move_cursor_up(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_down(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_right(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_left(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn write_line(&self, s: &str) -> std::io::Result<()> {
        self.write_str(s)
    }
    fn write_str(&self, s: &str) -> std::io::Result<()> {
        let s = s.trim();
        if !s.is_empty() {
            use std::io::Write;
            writeln!(std::io::stderr(), "{MARK}{s}")?;
        }
        Ok(())
    }
    fn clear_line(&self) -> std::io::Result<()> {
        Ok(())
    }
    fn flush(&self) -> std::io::Result<()> {
        Ok(())
    }
}
