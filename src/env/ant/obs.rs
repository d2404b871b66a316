//! Ant-pinpad's observation (App. A.2), from a state of the ant and the layout:
//!
//! | entries | what |
//! |---|---|
//! | 0 | torso height z |
//! | 1 … 4 | torso orientation, quaternion w, x, y, z |
//! | 5 … 12 | hinge angles (hip 1, ankle 1, …, ankle 4) |
//! | 13 … 15 | torso linear velocity, world frame |
//! | 16 … 18 | torso angular velocity, world frame |
//! | 19 … 26 | hinge angular velocities |
//! | 27, 28 | torso x, y divided by half the arena's side: in [−1, 1] inside the arena |
//! | 29 … 28 + 2O | per colour c: its cell's centre minus the torso's x, y, over the arena's side |
//! | … + 2W | per wall w: the same |
//! | last 2 | the torso's x, y within its cell, from its centre, over half a cell: in [−1, 1] (beyond, from the nearest cell, after a step out of the arena) |
//!
//! Entries 0 … 26 are the ant's proprioception (gym's `qpos[2:]` and `qvel`) with symlog,
//! sign(x) · ln(1 + |x|), applied; the rest are already of order 1. The dimension is
//! 27 + 2 + 2(O + W) + 2: 41 at the paper's O = 4, W = 1. Which colours were visited is not
//! shown, as on the grid: a model infers its progress from its history.

use super::body::{AntState, JOINTS};
use super::pinpad::Arena;

/// Entries of the proprioception: z, quaternion, angles, linear and angular velocity, hinge
/// velocities.
pub const PROPRIO: usize = 1 + 4 + JOINTS + 3 + 3 + JOINTS;

/// symlog(x) = sign(x) · ln(1 + |x|).
pub fn symlog(x: f32) -> f32 {
    x.signum() * x.abs().ln_1p()
}

/// The observation's length on `arena`.
pub fn obs_dim(arena: &Arena) -> usize {
    PROPRIO + 2 + 2 * (arena.grid.colours + arena.grid.walls) + 2
}

/// Writes the observation of `state` on the layout of cell codes `cells` (row-major, every
/// colour and wall present once) into `out` (length [`obs_dim`]).
pub fn write(arena: &Arena, cells: &[u8], state: &AntState, out: &mut [f32]) {
    assert_eq!(out.len(), obs_dim(arena), "observation buffer size");
    let proprio = std::iter::once(state.position[2])
        .chain(state.orientation)
        .chain(state.angles)
        .chain(state.linvel)
        .chain(state.angvel)
        .chain(state.joint_vels);
    for (o, v) in out.iter_mut().zip(proprio) {
        *o = symlog(v);
    }
    let [x, y] = [state.position[0], state.position[1]];
    let (half, side) = (arena.half(), 2.0 * arena.half());
    let mut at = PROPRIO;
    let mut put = |v: f32| {
        out[at] = v;
        at += 1;
    };
    put(x / half);
    put(y / half);
    // Colours, then walls, in the order of their codes 1 … O + W.
    for code in 1..=(arena.grid.colours + arena.grid.walls) as u8 {
        let cell = cells
            .iter()
            .position(|&c| c == code)
            .expect("every colour and wall is in the layout") as u16;
        let [cx, cy] = arena.centre(cell);
        put((cx - x) / side);
        put((cy - y) / side);
    }
    // After the step that left the arena, the nearest cell's centre.
    let inside = |v: f32| v.clamp(-half + 1e-4, half - 1e-4);
    let cell = arena
        .cell_at(inside(x), inside(y))
        .expect("a point inside the arena");
    let [cx, cy] = arena.centre(cell);
    put((x - cx) / (0.5 * arena.cell));
    put((y - cy) / (0.5 * arena.cell));
}
