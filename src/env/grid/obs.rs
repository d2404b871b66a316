//! Observation encodings of a gridworld-pinpad state (docs/environments.md, "Observation").
//!
//! `paper`: per cell (row-major) O colour channels, W wall channels and one agent channel, one-hot:
//! G²(W+O+1) = 637 at paper settings. `egocentric` (tempo's own, docs/presets.md): the same
//! map in a (2G−1)² window centred on the agent, so a small model need not learn translation;
//! the agent channel becomes an "outside the grid" channel. Neither shows which colours were
//! visited: the model must infer progress from history, as in the paper.

use super::rules::Grid;
use crate::env::ObsEncoding;

/// Channels per cell: O colours, W walls, then the agent (paper) or off-grid (egocentric) bit.
pub fn channels(grid: &Grid) -> usize {
    grid.colours + grid.walls + 1
}

/// Length of one observation vector.
pub fn obs_dim(encoding: ObsEncoding, grid: &Grid) -> usize {
    let window = match encoding {
        ObsEncoding::Paper => grid.size,
        ObsEncoding::Egocentric => 2 * grid.size - 1,
    };
    window * window * channels(grid)
}

/// Expands compact cell codes (0 empty, 1 + c colour c, 1 + O + w wall w) and the agent's cell
/// into the one-hot observation `out` (length [`obs_dim`]).
pub fn write(encoding: ObsEncoding, grid: &Grid, cells: &[u8], agent: u16, out: &mut [f32]) {
    let ch = channels(grid);
    let g = grid.size;
    assert_eq!(cells.len(), g * g, "cell codes of a {g}×{g} grid");
    assert_eq!(out.len(), obs_dim(encoding, grid), "observation buffer");
    out.fill(0.0);
    match encoding {
        ObsEncoding::Paper => {
            for (cell, &code) in cells.iter().enumerate() {
                if code != 0 {
                    out[cell * ch + code as usize - 1] = 1.0;
                }
            }
            out[agent as usize * ch + ch - 1] = 1.0;
        }
        ObsEncoding::Egocentric => {
            let w = 2 * g - 1;
            let (ar, ac) = (agent as usize / g, agent as usize % g);
            for wr in 0..w {
                for wc in 0..w {
                    // Window cell (wr, wc) shows grid cell (ar + wr − (g−1), ac + wc − (g−1)).
                    let base = (wr * w + wc) * ch;
                    let (r, c) = ((ar + wr).checked_sub(g - 1), (ac + wc).checked_sub(g - 1));
                    match (r, c) {
                        (Some(r), Some(c)) if r < g && c < g => {
                            let code = cells[r * g + c];
                            if code != 0 {
                                out[base + code as usize - 1] = 1.0;
                            }
                        }
                        _ => out[base + ch - 1] = 1.0,
                    }
                }
            }
        }
    }
}
