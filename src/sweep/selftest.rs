//! Synthetic stages for testing the sweep framework itself, switched on by a `[selftest]` table
//! in a sweep file (they replace the pipeline's stages for that sweep).
//!
//! `alpha` depends on the `env` section, `beta` on the `data` section and on `alpha`'s output.
//! Both sleep for `sleep_ms` in ten steps (each in the job's current thread grant), may be told to
//! be slow, fail, panic or abort their process for chosen runs, and append
//! `start ID` / `end ID` lines to an optional log, so tests can count executions per job across
//! processes (resume after SIGKILL, concurrent `tempo run`, Slurm workers) without real models.

use crate::job::JobContext;
use crate::stages::{Config, Metrics, Registry, Stage};
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

/// The `[selftest]` table of a sweep file.
#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SelfTest {
    /// How long every job sleeps.
    #[serde(default)]
    pub sleep_ms: u64,
    /// File to append `start ID` / `end ID` lines to.
    pub log: Option<PathBuf>,
    /// A job panics when all keys match: `stage` (optional) and config keys.
    #[serde(default)]
    pub panic_when: toml::Table,
    /// A job returns an error when all keys match (same form as `panic_when`).
    #[serde(default)]
    pub fail_when: toml::Table,
    /// A job aborts its process when all keys match (same form): what a failed allocation does.
    #[serde(default)]
    pub abort_when: toml::Table,
    /// A job sleeps five times as long when all keys match (same form).
    #[serde(default)]
    pub slow_when: toml::Table,
}

impl SelfTest {
    /// The two synthetic stages, configured by this table.
    pub fn registry(&self) -> Registry {
        Registry::new(vec![
            Box::new(Synthetic {
                name: "alpha",
                reads: "env",
                inputs: &[],
                test: self.clone(),
            }),
            Box::new(Synthetic {
                name: "beta",
                reads: "data",
                inputs: &["alpha"],
                test: self.clone(),
            }),
        ])
    }
}

struct Synthetic {
    name: &'static str,
    reads: &'static str,
    inputs: &'static [&'static str],
    test: SelfTest,
}

impl Synthetic {
    fn matches(&self, when: &toml::Table, config: &Config) -> bool {
        !when.is_empty()
            && when.iter().all(|(k, v)| {
                if k == "stage" {
                    v.as_str() == Some(self.name)
                } else {
                    config.get(k).is_ok_and(|c| &c == v)
                }
            })
    }

    fn log(&self, line: &str) -> Result<()> {
        if let Some(path) = &self.test.log {
            // One short write with O_APPEND: lines from concurrent processes never interleave.
            let mut f = std::fs::File::options()
                .create(true)
                .append(true)
                .open(path)?;
            f.write_all(format!("{line}\n").as_bytes())?;
        }
        Ok(())
    }
}

impl Stage for Synthetic {
    fn name(&self) -> &'static str {
        self.name
    }

    fn about(&self) -> &'static str {
        "a synthetic stage of the sweep framework's self-test"
    }

    fn inputs(&self) -> &'static [&'static str] {
        self.inputs
    }

    fn section(&self, config: &Config) -> toml::Value {
        let mut t = toml::Table::new();
        t.insert(
            self.reads.into(),
            config.get(self.reads).expect("a section of every config"),
        );
        t.insert(
            "selftest".into(),
            toml::Value::try_from(&self.test).expect("serialises"),
        );
        toml::Value::Table(t)
    }

    fn reads(&self, _config: &Config) -> Vec<&'static str> {
        vec![self.reads]
    }

    fn run(&self, config: &Config, ctx: &JobContext) -> Result<Metrics> {
        self.log(&format!("start {}", ctx.id))?;
        let bar = crate::progress::bar(10, self.name);
        let slow = if self.matches(&self.test.slow_when, config) {
            5
        } else {
            1
        };
        // Ten "steps", each in the job's current grant, as a training loop runs them.
        let mut most = 0;
        for _ in 0..10 {
            most = most.max(ctx.in_pool(|| {
                std::thread::sleep(Duration::from_millis(slow * self.test.sleep_ms / 10));
                rayon::current_num_threads()
            }));
            bar.inc(1);
        }
        bar.finish_and_clear();
        if self.matches(&self.test.abort_when, config) {
            eprintln!("selftest: {} told to abort", ctx.id);
            std::process::abort();
        }
        if self.matches(&self.test.panic_when, config) {
            panic!("selftest: {} told to panic", ctx.id);
        }
        if self.matches(&self.test.fail_when, config) {
            bail!("selftest: {} told to fail", ctx.id);
        }
        let mut text = format!("{} {}\n", ctx.id, config.get(self.reads)?);
        for up in self.inputs {
            let path = ctx.upstream_dir(up)?.join("out.txt");
            text += &std::fs::read_to_string(&path)
                .with_context(|| format!("cannot read {}", path.display()))?;
        }
        std::fs::write(ctx.dir.join("out.txt"), text)?;
        ctx.log("wrote out.txt");
        self.log(&format!("end {}", ctx.id))?;
        let mut m = Metrics::new();
        m.insert("threads".into(), ctx.threads.into());
        // What the stage really runs in, which the thread budget's tests compare with `threads`.
        m.insert("pool_threads".into(), rayon::current_num_threads().into());
        m.insert("pool_threads_max".into(), most.into());
        m.insert("seed".into(), config.data.seed.into());
        Ok(m)
    }
}
