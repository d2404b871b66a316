//! β/z traces of a metacontroller on held-out trajectories: a JSON MCAP channel `/meta` that
//! Foxglove plots, and the text view `tempo inspect` prints.

use anyhow::Result;
use std::path::Path;

/// One trajectory's evaluation record: β and z per real step, with labels.
pub struct Trace {
    pub index: usize,
    pub beta: Vec<f32>,
    pub z: Vec<Vec<f32>>,
    pub actions: Vec<usize>,
    pub subgoals: Vec<u8>,
    pub switches: Vec<bool>,
}

impl Trace {
    /// The true subgoal segments as inclusive step ranges `(start, end)`, in order.
    pub fn segments(&self) -> Vec<(usize, usize)> {
        let n = self.subgoals.len();
        let mut out = Vec::new();
        let mut start = 0;
        for s in 0..n {
            if s + 1 == n || self.switches[s + 1] {
                out.push((start, s));
                start = s + 1;
            }
        }
        out
    }

    /// Two text rows over time: `β` marks steps with β > 0.5, `truth` the true subgoal changes
    /// (and the first step); then the code at the middle of each true segment.
    pub fn render(&self) -> String {
        let row = |f: &dyn Fn(usize) -> bool| -> String {
            (0..self.beta.len())
                .map(|s| if f(s) { '|' } else { '.' })
                .collect()
        };
        let mut out = format!(
            "trajectory {} ({} steps)\n  β>0.5 {}\n  truth {}\n",
            self.index,
            self.beta.len(),
            row(&|s| self.beta[s] > 0.5),
            row(&|s| s == 0 || self.switches[s]),
        );
        for (start, end) in self.segments() {
            let z: Vec<String> = self.z[(start + end) / 2]
                .iter()
                .map(|v| format!("{v:+.2}"))
                .collect();
            out += &format!(
                "  subgoal {} (t {start}..={end}): z = [{}]\n",
                self.subgoals[end],
                z.join(" ")
            );
        }
        out
    }
}

/// Reads the traces of [`write_traces`] back; `None` when `path` has no `/meta` channel.
pub fn read_traces(path: &Path) -> Result<Option<Vec<Trace>>> {
    let Some(rows) = crate::data::mcap_io::read_json_trace(path, "/meta")? else {
        return Ok(None);
    };
    let mut traces: Vec<Trace> = Vec::new();
    for (i, row) in rows.iter().enumerate() {
        let bad = || anyhow::anyhow!("{}: /meta message {i} lacks a field", path.display());
        let index = row["trajectory"].as_u64().ok_or_else(bad)? as usize;
        if traces.last().is_none_or(|t| t.index != index) {
            traces.push(Trace {
                index,
                beta: vec![],
                z: vec![],
                actions: vec![],
                subgoals: vec![],
                switches: vec![],
            });
        }
        let t = traces.last_mut().expect("pushed above");
        t.beta.push(row["beta"].as_f64().ok_or_else(bad)? as f32);
        let z = row["z"].as_array().ok_or_else(bad)?;
        t.z.push(
            z.iter()
                .map(|v| v.as_f64().unwrap_or(f64::NAN) as f32)
                .collect(),
        );
        t.actions
            .push(row["action"].as_u64().ok_or_else(bad)? as usize);
        t.subgoals
            .push(row["subgoal"].as_u64().ok_or_else(bad)? as u8);
        t.switches.push(row["switch"].as_bool().ok_or_else(bad)?);
    }
    Ok(Some(traces))
}

/// β, z, actions and ground-truth subgoals per step as a JSON MCAP channel `/meta`
/// (trajectories one after another on a 10 Hz clock).
pub fn write_traces(path: &Path, traces: &[Trace]) -> Result<()> {
    let mut rows = Vec::new();
    let mut time = 0u64;
    for tr in traces {
        for s in 0..tr.beta.len() {
            rows.push((
                time,
                serde_json::json!({
                    "trajectory": tr.index, "t": s, "beta": tr.beta[s], "z": tr.z[s],
                    "action": tr.actions[s], "subgoal": tr.subgoals[s], "switch": tr.switches[s],
                }),
            ));
            time += 100_000_000;
        }
        time += 1_000_000_000;
    }
    crate::data::mcap_io::write_json_trace(path, "/meta", &rows)
}
