//! Ant-pinpad's rules (App. A.2; docs/environments.md, "Ant-pinpad"): the grid's pinpad laid on
//! the floor as square cells of side `cell` metres, walked by the ant.
//!
//! The cell-level state is a grid [`Episode`] (layout, task, progress, subgoal labels, step
//! count and truncation), moved whenever the torso's centre enters another cell, so the visit
//! rule is the grid's own: a colour counts when entered from a different cell, the next colour
//! advances the task, any other colour ends the episode. On top of it the ant fails when its
//! centre enters a wall cell (`wall`), leaves the arena (`out_of_bounds`), or its torso height
//! leaves [0.2, 1.0] m (`fell`).
//!
//! The arena is centred on the origin: cell (row r, column c) of the row-major layout spans
//! x ∈ [c·s − G·s/2, (c+1)·s − G·s/2] and y ∈ [G·s/2 − (r+1)·s, G·s/2 − r·s], so row 0 is the
//! far +y edge and the grid's "up" is +y.

use super::body::{Ant, AntState, JOINTS, Solver, joint_range};
use crate::env::grid::{Episode, Grid, Layout};
use crate::env::tasks::Task;
use crate::env::{Status, StepInfo};
use rand::Rng;

/// The ant's failure kinds, in [`crate::env::Rules::failure_kinds`] order.
pub const FAILURES: &[&str] = &["wrong_colour", "wall", "out_of_bounds", "fell"];
/// The torso heights within which the ant is upright, m (App. A.2).
pub const HEIGHT_RANGE: [f32; 2] = [0.2, 1.0];
/// Half-width of the uniform noise on the initial hinge angles and on every initial velocity
/// (App. A.2: "uniform within ±0.1 of zero").
pub const INIT_NOISE: f32 = 0.1;
/// Ant-pinpad's subgoals are single colours.
pub const SUBGOAL_LEN: usize = 1;

/// The cells of the floor: the grid's rules and the cell size.
#[derive(Clone, Debug, PartialEq)]
pub struct Arena {
    /// G, O, W and T (T in control steps).
    pub grid: Grid,
    /// Side of one cell, m.
    pub cell: f32,
    /// rapier's solver settings for every episode.
    pub solver: Solver,
}

impl Arena {
    /// The arena the `env` config section describes.
    pub fn new(cfg: &crate::env::EnvConfig) -> Arena {
        Arena {
            grid: Grid::new(cfg),
            cell: cfg.cell as f32,
            solver: Solver {
                iterations: cfg.solver_iterations,
                limits: cfg.joint_limits,
            },
        }
    }

    /// Half the arena's side, m.
    pub fn half(&self) -> f32 {
        0.5 * self.grid.size as f32 * self.cell
    }

    /// Centre of `cell` (row-major index), m.
    pub fn centre(&self, cell: u16) -> [f32; 2] {
        let g = self.grid.size as u16;
        let (r, c) = ((cell / g) as f32, (cell % g) as f32);
        [
            (c + 0.5) * self.cell - self.half(),
            self.half() - (r + 0.5) * self.cell,
        ]
    }

    /// The cell holding point (x, y), or `None` outside the arena.
    pub fn cell_at(&self, x: f32, y: f32) -> Option<u16> {
        let g = self.grid.size as f32;
        let c = ((x + self.half()) / self.cell).floor();
        let r = ((self.half() - y) / self.cell).floor();
        (c >= 0.0 && c < g && r >= 0.0 && r < g).then_some((r * g + c) as u16)
    }

    /// A fresh initial state in `layout`'s start cell (App. A.2): the torso anywhere in the
    /// cell, uniformly; a uniform yaw; hinge angles uniform within ±0.1 rad of 0, clipped into
    /// their ranges; every velocity uniform within ±0.1.
    pub fn initial_state(&self, layout: &Layout, rng: &mut impl Rng) -> AntState {
        let [cx, cy] = self.centre(layout.start);
        let h = 0.5 * self.cell;
        // Strictly inside the cell: a draw on its edge would already count as the next cell.
        let inside = 0.999;
        let x = cx + inside * rng.random_range(-h..h);
        let y = cy + inside * rng.random_range(-h..h);
        let yaw = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        let mut state = AntState::rest(x, y, yaw);
        let mut noise = || rng.random_range(-INIT_NOISE..INIT_NOISE);
        for j in 0..JOINTS {
            let [lo, hi] = joint_range(j);
            state.angles[j] = noise().clamp(lo, hi);
        }
        for v in state
            .linvel
            .iter_mut()
            .chain(&mut state.angvel)
            .chain(&mut state.joint_vels)
        {
            *v = noise();
        }
        state
    }
}

/// One running episode: the ant and the cell-level task state.
pub struct AntEpisode {
    /// The cell-level state; its `agent` is the cell holding the torso's centre.
    pub episode: Episode,
    /// The simulated ant.
    pub ant: Ant,
}

impl AntEpisode {
    /// A fresh episode of `task` on `layout` from `state`.
    pub fn new(arena: &Arena, layout: Layout, task: Task, state: &AntState) -> AntEpisode {
        AntEpisode {
            episode: Episode::with_subgoal_len(layout, task, SUBGOAL_LEN),
            ant: Ant::new(state, arena.solver),
        }
    }

    /// Whether the episode has ended.
    pub fn done(&self) -> bool {
        self.episode.done()
    }

    /// One control step: the controls (MuJoCo's actuator order) through the physics, then the
    /// rules on where the torso's centre ended up.
    pub fn step(&mut self, arena: &Arena, controls: &[f32]) -> StepInfo {
        assert!(!self.done(), "stepping an episode that has ended");
        self.ant.step(controls);
        let [x, y, z] = self.ant.position();
        if !(HEIGHT_RANGE[0]..=HEIGHT_RANGE[1]).contains(&z) || !z.is_finite() {
            return self.episode.fail(&arena.grid, "fell");
        }
        match arena.cell_at(x, y) {
            None => self.episode.fail(&arena.grid, "out_of_bounds"),
            Some(cell) if arena.grid.is_wall(self.episode.layout.cells[cell as usize]) => {
                self.episode.fail(&arena.grid, "wall")
            }
            Some(cell) => self.episode.move_to(&arena.grid, cell),
        }
    }

    /// How the episode stands.
    pub fn status(&self) -> Status {
        self.episode.status
    }
}
