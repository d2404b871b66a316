//! The compact binary encoding of trajectories inside MCAP messages (little-endian).
//!
//! `/episodes` message (encoding `tempo.episode.v1`):
//! `u32 index, u16 task, u8 outcome, u16 L, u16 n_cells, n_cells × u8 cell codes,
//!  (L+1) × u16 agent cells, L × u8 actions`.
//! `/labels` message (encoding `tempo.labels.v1`):
//! `u32 index, u16 L, L × u8 subgoal labels, L × u8 switch flags (0 or 1)`.

use super::{Outcome, Trajectory};

/// Encoding name of the `/episodes` channel.
pub const EPISODE_ENCODING: &str = "tempo.episode.v1";
/// Encoding name of the `/labels` channel.
pub const LABEL_ENCODING: &str = "tempo.labels.v1";

pub fn encode_episode(index: u32, t: &Trajectory) -> Vec<u8> {
    let mut b = Vec::with_capacity(13 + t.cells.len() + 3 * t.positions.len());
    b.extend_from_slice(&index.to_le_bytes());
    b.extend_from_slice(&t.task.to_le_bytes());
    b.push(match t.outcome {
        Outcome::Success => 0,
        Outcome::WrongColour => 1,
        Outcome::Truncated => 2,
    });
    b.extend_from_slice(&(t.len() as u16).to_le_bytes());
    b.extend_from_slice(&(t.cells.len() as u16).to_le_bytes());
    b.extend_from_slice(&t.cells);
    for p in &t.positions {
        b.extend_from_slice(&p.to_le_bytes());
    }
    b.extend_from_slice(&t.actions);
    b
}

pub fn encode_labels(index: u32, t: &Trajectory) -> Vec<u8> {
    let mut b = Vec::with_capacity(6 + 2 * t.len());
    b.extend_from_slice(&index.to_le_bytes());
    b.extend_from_slice(&(t.len() as u16).to_le_bytes());
    b.extend_from_slice(&t.subgoals);
    b.extend(t.switches.iter().map(|&s| s as u8));
    b
}

/// A trajectory without labels, and its index.
pub fn decode_episode(data: &[u8]) -> Result<(u32, Trajectory), String> {
    let mut r = Reader { data, at: 0 };
    let index = r.u32()?;
    let task = r.u16()?;
    let outcome = match r.u8()? {
        0 => Outcome::Success,
        1 => Outcome::WrongColour,
        2 => Outcome::Truncated,
        other => return Err(format!("unknown outcome code {other}")),
    };
    let len = r.u16()? as usize;
    let n_cells = r.u16()? as usize;
    let cells = r.bytes(n_cells)?.to_vec();
    let positions = (0..=len).map(|_| r.u16()).collect::<Result<Vec<_>, _>>()?;
    let actions = r.bytes(len)?.to_vec();
    r.end()?;
    Ok((
        index,
        Trajectory {
            task,
            cells,
            positions,
            actions,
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
