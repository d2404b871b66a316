//! The compact binary encoding of trajectories inside MCAP messages (little-endian).
//!
//! `/episodes` message (encoding `tempo.episode.v1`):
//! `u32 index, u16 task, u8 outcome, u16 L, u16 n_cells, n_cells × u8 cell codes,
//!  (L+1) × u16 agent cells, L × u8 actions`. The outcome byte is 0 success, 1 the environment's
//! first failure kind (the grid's wrong colour), 2 truncated, 2 + k its failure kind k ≥ 1.
//! With continuous actions (encoding `tempo.episode.v2`, the ant), the L action bytes give way to
//! `u16 action dim A, L × A f32 actions, u16 state dim S, (L+1) × S f32 states`.
//! `/labels` message (encoding `tempo.labels.v1`):
//! `u32 index, u16 L, L × u8 subgoal labels, L × u8 switch flags (0 or 1)`.

use crate::env::{Status, Trajectory};

/// Encoding name of the `/episodes` channel of an environment with discrete actions.
pub const EPISODE_ENCODING: &str = "tempo.episode.v1";
/// Encoding name of the `/episodes` channel of an environment with continuous actions.
pub const CONTINUOUS_EPISODE_ENCODING: &str = "tempo.episode.v2";
/// Encoding name of the `/labels` channel.
pub const LABEL_ENCODING: &str = "tempo.labels.v1";

/// The outcome byte of `status` among the environment's failure `kinds`.
fn outcome_code(status: Status, kinds: &[&str]) -> u8 {
    match status {
        Status::Success => 0,
        Status::Truncated | Status::Running => 2,
        Status::Failed(kind) => match kinds.iter().position(|k| *k == kind) {
            Some(0) => 1,
            Some(k) => 2 + k as u8,
            None => panic!("failure kind `{kind}` is not one of the environment's {kinds:?}"),
        },
    }
}

/// The status of an outcome byte, or an error for a byte no failure kind has.
fn outcome_of(code: u8, kinds: &[&'static str]) -> Result<Status, String> {
    let failure = |k: usize| {
        kinds
            .get(k)
            .map(|&kind| Status::Failed(kind))
            .ok_or_else(|| format!("unknown outcome code {code}"))
    };
    match code {
        0 => Ok(Status::Success),
        1 => failure(0),
        2 => Ok(Status::Truncated),
        k => failure(k as usize - 2),
    }
}

/// The `/episodes` message of trajectory `index`: `tempo.episode.v2` when it has continuous
/// actions or states, else v1.
pub fn encode_episode(index: u32, t: &Trajectory, kinds: &[&str]) -> Vec<u8> {
    let continuous = !t.controls.is_empty() || !t.states.is_empty();
    let floats = 4 * (t.controls.len() + t.states.len());
    let mut b = Vec::with_capacity(17 + t.cells.len() + 3 * t.positions.len() + floats);
    b.extend_from_slice(&index.to_le_bytes());
    b.extend_from_slice(&t.task.to_le_bytes());
    b.push(outcome_code(t.outcome, kinds));
    b.extend_from_slice(&(t.len() as u16).to_le_bytes());
    b.extend_from_slice(&(t.cells.len() as u16).to_le_bytes());
    b.extend_from_slice(&t.cells);
    for p in &t.positions {
        b.extend_from_slice(&p.to_le_bytes());
    }
    if !continuous {
        b.extend_from_slice(&t.actions);
        return b;
    }
    for (values, rows) in [(&t.controls, t.len()), (&t.states, t.len() + 1)] {
        let dim = values.len().checked_div(rows).unwrap_or(0);
        assert_eq!(dim * rows, values.len(), "ragged rows in a trajectory");
        b.extend_from_slice(&(dim as u16).to_le_bytes());
        for v in values.iter() {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    b
}

/// The `/labels` message of trajectory `index`.
pub fn encode_labels(index: u32, t: &Trajectory) -> Vec<u8> {
    let mut b = Vec::with_capacity(6 + 2 * t.len());
    b.extend_from_slice(&index.to_le_bytes());
    b.extend_from_slice(&(t.len() as u16).to_le_bytes());
    b.extend_from_slice(&t.subgoals);
    b.extend(t.switches.iter().map(|&s| s as u8));
    b
}

/// A trajectory without labels, and its index, from a message of `encoding` (v1 or v2).
pub fn decode_episode(
    data: &[u8],
    kinds: &[&'static str],
    encoding: &str,
) -> Result<(u32, Trajectory), String> {
    let continuous = match encoding {
        EPISODE_ENCODING => false,
        CONTINUOUS_EPISODE_ENCODING => true,
        other => return Err(format!("unknown episode encoding `{other}`")),
    };
    let mut r = Reader { data, at: 0 };
    let index = r.u32()?;
    let task = r.u16()?;
    let outcome = outcome_of(r.u8()?, kinds)?;
    let len = r.u16()? as usize;
    let n_cells = r.u16()? as usize;
    let cells = r.bytes(n_cells)?.to_vec();
    let positions = (0..=len).map(|_| r.u16()).collect::<Result<Vec<_>, _>>()?;
    let (mut actions, mut controls, mut states) = (Vec::new(), Vec::new(), Vec::new());
    if continuous {
        controls = r.floats(len)?;
        states = r.floats(len + 1)?;
    } else {
        actions = r.bytes(len)?.to_vec();
    }
    r.end()?;
    Ok((
        index,
        Trajectory {
            task,
            cells,
            positions,
            actions,
            controls,
            states,
            subgoals: Vec::new(),
            switches: Vec::new(),
            outcome,
        },
    ))
}

/// Labels and switch flags, and the episode index they belong to.
pub fn decode_labels(data: &[u8]) -> Result<(u32, Vec<u8>, Vec<bool>), String> {
    let mut r = Reader { data, at: 0 };
    let index = r.u32()?;
    let len = r.u16()? as usize;
    let subgoals = r.bytes(len)?.to_vec();
    let switches = r
        .bytes(len)?
        .iter()
        .map(|&b| match b {
            0 => Ok(false),
            1 => Ok(true),
            other => Err(format!("switch flag {other} is neither 0 nor 1")),
        })
        .collect::<Result<_, _>>()?;
    r.end()?;
    Ok((index, subgoals, switches))
}

struct Reader<'a> {
    data: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn bytes(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.at + n;
        let out = self.data.get(self.at..end).ok_or_else(|| {
            format!(
                "message ends after {} bytes, expected at least {end}",
                self.data.len()
            )
        })?;
        self.at = end;
        Ok(out)
    }
    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.bytes(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, String> {
        Ok(u16::from_le_bytes(self.bytes(2)?.try_into().unwrap()))
    }
    /// `u16 dim`, then `rows × dim` f32.
    fn floats(&mut self, rows: usize) -> Result<Vec<f32>, String> {
        let dim = self.u16()? as usize;
        let bytes = self.bytes(4 * rows * dim)?;
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }

    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.bytes(4)?.try_into().unwrap()))
    }
    fn end(&self) -> Result<(), String> {
        if self.at == self.data.len() {
            Ok(())
        } else {
            Err(format!(
                "{} unexpected trailing bytes",
                self.data.len() - self.at
            ))
        }
    }
}
