//! Gridworld-pinpad's rules (App. A.1; docs/environments.md): visit coloured cells in the task's
//! order, exactly as the paper states it: a G×G grid holds O uniquely coloured cells and W walls;
//! the agent moves in 4 directions, and moving into a wall or off the grid is a no-op. A colour is
//! *visited* when the agent enters its cell from a different cell. Visiting the next colour of the
//! task advances it; visiting any other colour ends the episode; completing the task ends it with
//! reward 1; otherwise the reward is 0, and the episode is truncated after T steps. Layouts
//! (colours, walls, agent) are resampled every episode without overlap, and a layout in which the
//! task cannot be completed within T steps is rejected and resampled (and counted).

use crate::env::tasks::{self, Task};
use crate::env::{EnvConfig, LayoutStats, Status, StepInfo};
use rand::Rng;
use std::collections::VecDeque;
use std::sync::Arc;

/// The four moves; index = action id.
pub const ACTIONS: usize = 4;
/// Row/column offsets of actions 0 = up, 1 = right, 2 = down, 3 = left.
const DELTAS: [(i32, i32); ACTIONS] = [(-1, 0), (0, 1), (1, 0), (0, -1)];
/// Arrows for text rendering, by action id.
pub const ARROWS: [char; ACTIONS] = ['↑', '→', '↓', '←'];

/// Attempts at drawing a solvable layout before giving up with an error.
const MAX_LAYOUT_ATTEMPTS: u32 = 100_000;
/// Distance of an unreachable cell.
pub const UNREACHABLE: u16 = u16::MAX;

/// What occupies one cell, in the compact code stored in datasets:
/// 0 = empty, 1 + c = colour c, 1 + O + w = wall w.
pub type CellCode = u8;

/// The static part of an episode: what is in each cell (row-major) and where the agent starts.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layout {
    /// G² cell codes, row-major.
    pub cells: Vec<CellCode>,
    /// The cell index of each colour.
    pub colour_cells: Vec<u16>,
    /// The agent's starting cell.
    pub start: u16,
}

impl Layout {
    /// Rebuilds a layout from stored cell codes (as in a dataset) and a starting cell.
    pub fn from_cells(grid: &Grid, cells: Vec<CellCode>, start: u16) -> anyhow::Result<Layout> {
        anyhow::ensure!(
            cells.len() == grid.cells(),
            "{} cell codes for a {}×{} grid",
            cells.len(),
            grid.size,
            grid.size
        );
        let colour_cells = (0..grid.colours as u8)
            .map(|c| {
                cells
                    .iter()
                    .position(|&x| x == c + 1)
                    .map(|i| i as u16)
                    .ok_or_else(|| anyhow::anyhow!("colour {c} is missing from the layout"))
            })
            .collect::<anyhow::Result<_>>()?;
        Ok(Layout {
            cells,
            colour_cells,
            start,
        })
    }
}

/// The failure kind of an episode that entered a colour other than the next one.
pub const WRONG_COLOUR: &str = "wrong_colour";

/// The rules of one grid, shared by every episode on it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Grid {
    /// G.
    pub size: usize,
    /// O.
    pub colours: usize,
    /// W.
    pub walls: usize,
    /// T.
    pub max_steps: usize,
}

impl Grid {
    /// The grid described by the `env` config section.
    pub fn new(cfg: &EnvConfig) -> Grid {
        Grid {
            size: cfg.grid,
            colours: cfg.colours,
            walls: cfg.walls,
            max_steps: cfg.max_steps,
        }
    }

    /// G².
    pub fn cells(&self) -> usize {
        self.size * self.size
    }

    /// The cell reached from `cell` by `action`, or `cell` itself for a move off the grid.
    /// Walls are not considered here.
    pub fn neighbour(&self, cell: u16, action: usize) -> u16 {
        let g = self.size as i32;
        let (r, c) = (cell as i32 / g, cell as i32 % g);
        let (dr, dc) = DELTAS[action];
        let (nr, nc) = (r + dr, c + dc);
        if nr < 0 || nr >= g || nc < 0 || nc >= g {
            cell
        } else {
            (nr * g + nc) as u16
        }
    }

    /// Whether a cell code is a wall.
    pub fn is_wall(&self, code: CellCode) -> bool {
        code as usize > self.colours
    }

    /// The colour in a cell, if any.
    pub fn colour_of(&self, code: CellCode) -> Option<u8> {
        (code >= 1 && code as usize <= self.colours).then(|| code - 1)
    }

    /// Where an action from `cell` really leads: the neighbour, or `cell` when a wall or the edge
    /// blocks the move.
    pub fn destination(&self, layout: &Layout, cell: u16, action: usize) -> u16 {
        let next = self.neighbour(cell, action);
        if self.is_wall(layout.cells[next as usize]) {
            cell
        } else {
            next
        }
    }

    /// Steps needed to *enter* the cell of `target` from each cell, moving only through cells that
    /// are neither walls nor other colours (entering those would be a no-op or end the episode).
    /// Obstacle cells get [`UNREACHABLE`]; the target itself gets 0.
    pub fn distances_to(&self, layout: &Layout, target: u8) -> Vec<u16> {
        let goal = layout.colour_cells[target as usize];
        let mut dist = vec![UNREACHABLE; self.cells()];
        dist[goal as usize] = 0;
        let mut queue = VecDeque::from([goal]);
        while let Some(cell) = queue.pop_front() {
            for a in 0..ACTIONS {
                let n = self.neighbour(cell, a);
                if n != cell && dist[n as usize] == UNREACHABLE && self.passable(layout, n, target)
                {
                    dist[n as usize] = dist[cell as usize] + 1;
                    queue.push_back(n);
                }
            }
        }
        dist
    }

    /// Whether the agent may walk through `cell` on its way to `target`.
    fn passable(&self, layout: &Layout, cell: u16, target: u8) -> bool {
        let code = layout.cells[cell as usize];
        code == 0 || self.colour_of(code) == Some(target)
    }

    /// The shortest number of steps to enter `target`'s cell from `from` (which may be any cell,
    /// including a colour the agent stands on, or the target itself: then it must leave and come
    /// back), or `None` if it cannot be reached.
    pub fn leg_length(&self, dist: &[u16], from: u16) -> Option<u16> {
        (0..ACTIONS)
            .map(|a| self.neighbour(from, a))
            .filter(|&n| n != from && dist[n as usize] != UNREACHABLE)
            .map(|n| dist[n as usize] + 1)
            .min()
    }

    /// The length of the shortest completion of `task` from the layout's start, or why there is none.
    pub fn shortest_completion(&self, layout: &Layout, task: &[u8]) -> Result<usize, Rejection> {
        let mut from = layout.start;
        let mut total = 0usize;
        for &target in task {
            let dist = self.distances_to(layout, target);
            total += self.leg_length(&dist, from).ok_or(Rejection::Blocked)? as usize;
            from = layout.colour_cells[target as usize];
        }
        if total > self.max_steps {
            return Err(Rejection::TooLong);
        }
        Ok(total)
    }

    /// Draws layouts until one admits a completion of `task` within T steps.
    pub fn sample_layout(
        &self,
        task: &[u8],
        rng: &mut impl Rng,
        stats: &mut LayoutStats,
    ) -> anyhow::Result<Layout> {
        for _ in 0..MAX_LAYOUT_ATTEMPTS {
            let layout = self.random_layout(rng);
            match self.shortest_completion(&layout, task) {
                Ok(_) => {
                    stats.accepted += 1;
                    return Ok(layout);
                }
                Err(Rejection::Blocked) => stats.blocked += 1,
                Err(Rejection::TooLong) => stats.too_long += 1,
            }
        }
        anyhow::bail!(
            "no layout of a {g}×{g} grid with {} colours and {} walls lets task {} finish within \
             {} steps ({} attempts); lower env.walls or raise env.max_steps",
            self.colours,
            self.walls,
            tasks::format_task(task),
            self.max_steps,
            MAX_LAYOUT_ATTEMPTS,
            g = self.size,
        )
    }

    /// Colours, walls and agent on distinct uniformly drawn cells.
    fn random_layout(&self, rng: &mut impl Rng) -> Layout {
        let n = self.cells();
        let mut order: Vec<u16> = (0..n as u16).collect();
        let take = self.colours + self.walls + 1;
        for i in 0..take {
            let j = rng.random_range(i..n);
            order.swap(i, j);
        }
        let mut cells = vec![0; n];
        for (c, &cell) in order[..self.colours].iter().enumerate() {
            cells[cell as usize] = 1 + c as u8;
        }
        for (w, &cell) in order[self.colours..self.colours + self.walls]
            .iter()
            .enumerate()
        {
            cells[cell as usize] = 1 + (self.colours + w) as u8;
        }
        Layout {
            cells,
            colour_cells: order[..self.colours].to_vec(),
            start: order[take - 1],
        }
    }
}

/// Why a layout was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rejection {
    Blocked,
    TooLong,
}

/// One running episode: a layout, a task, and the agent's progress through it.
#[derive(Clone, Debug)]
pub struct Episode {
    pub layout: Layout,
    pub task: Task,
    /// The agent's cell.
    pub agent: u16,
    /// Colours of the task visited so far.
    pub progress: usize,
    /// Steps taken.
    pub t: usize,
    pub status: Status,
    /// Colours per abstract subgoal (pairs on the grid, single colours on the ant).
    subgoal_len: usize,
    /// Subgoal labels of the task's chunks.
    labels: Vec<u8>,
    /// Task-agnostic mode: any of these tasks is accepted, and `task` follows whichever one the
    /// colours visited so far agree with.
    candidates: Option<Arc<[Task]>>,
}

impl Episode {
    /// A fresh episode on `layout` whose subgoals are the grid's colour pairs.
    pub fn new(layout: Layout, task: Task) -> Episode {
        Episode::with_subgoal_len(layout, task, tasks::GRID_SUBGOAL_LEN)
    }

    /// A fresh episode on `layout` whose subgoals are chunks of `subgoal_len` colours.
    pub fn with_subgoal_len(layout: Layout, task: Task, subgoal_len: usize) -> Episode {
        let labels = tasks::subgoal_labels(&task, subgoal_len);
        Episode {
            agent: layout.start,
            layout,
            task,
            progress: 0,
            t: 0,
            status: Status::Running,
            subgoal_len,
            labels,
            candidates: None,
        }
    }

    /// A fresh episode that succeeds when the visited colours complete *any* of `candidates`, and
    /// ends at the first colour that no candidate continues with. A model never told its task is
    /// measured this way (the layout is solvable for `task`, which must be one of them).
    pub fn any_of(self, candidates: Arc<[Task]>) -> Episode {
        assert!(
            candidates.contains(&self.task),
            "the layout's task must be a candidate"
        );
        Episode {
            candidates: Some(candidates),
            ..self
        }
    }

    /// The colours visited so far, in order.
    pub fn visited(&self) -> &[u8] {
        &self.task[..self.progress]
    }

    /// Whether entering `colour` now continues the task (or, task-agnostic, some candidate);
    /// switches `task` to that candidate if needed.
    fn accept(&mut self, colour: u8) -> bool {
        if colour == self.task[self.progress] {
            return true;
        }
        let (visited, progress) = (self.visited(), self.progress);
        let next = self.candidates.as_ref().and_then(|c| {
            c.iter()
                .find(|t| t.len() > progress && t[..progress] == *visited && t[progress] == colour)
                .cloned()
        });
        match next {
            Some(task) => {
                self.labels = tasks::subgoal_labels(&task, self.subgoal_len);
                self.task = task;
                true
            }
            None => false,
        }
    }

    /// The colour to visit next (meaningful while running).
    pub fn target(&self) -> u8 {
        self.task[self.progress.min(self.task.len() - 1)]
    }

    /// Index of the abstract subgoal being pursued.
    pub fn subgoal_index(&self) -> usize {
        (self.progress / self.subgoal_len).min(self.labels.len() - 1)
    }

    /// Ground-truth label of the subgoal being pursued (the colour pair: 0-1 → 0, …, 6-7 → 3).
    pub fn subgoal(&self) -> u8 {
        self.labels[self.subgoal_index()]
    }

    /// The subgoals started so far, in order, each with whether it was completed.
    pub fn subgoal_progress(&self) -> Vec<(u8, bool)> {
        let len = self.subgoal_len;
        self.visited()
            .chunks(len)
            .map(|chunk| (chunk[0] / len as u8, chunk.len() == len))
            .collect()
    }

    /// Whether the episode has ended.
    pub fn done(&self) -> bool {
        self.status != Status::Running
    }

    /// Applies one action under the rules above.
    pub fn step(&mut self, grid: &Grid, action: usize) -> StepInfo {
        assert!(action < ACTIONS, "action {action} out of range 0..4");
        let next = grid.destination(&self.layout, self.agent, action);
        self.move_to(grid, next)
    }

    /// One step after which the agent is in cell `next` (its own cell or any other that is not
    /// a wall): the visit rule, the step count and truncation at T. The grid reaches `next` by
    /// one move; the ant by walking, so it may also arrive diagonally.
    pub fn move_to(&mut self, grid: &Grid, next: u16) -> StepInfo {
        assert!(!self.done(), "stepping an episode that has ended");
        let subgoal_index = self.subgoal_index();
        // Read before a task-agnostic episode's labels can follow another candidate task.
        let subgoal = self.labels[subgoal_index];
        let mut reward = 0.0;
        // A colour counts only when entered from a different cell.
        let entered = (next != self.agent)
            .then(|| grid.colour_of(self.layout.cells[next as usize]))
            .flatten();
        if let Some(colour) = entered {
            if self.accept(colour) {
                self.progress += 1;
                if self.progress == self.task.len() {
                    self.status = Status::Success;
                    reward = 1.0;
                }
            } else {
                self.status = Status::Failed(WRONG_COLOUR);
            }
        }
        self.agent = next;
        self.finish_step(grid, subgoal_index, subgoal, reward)
    }

    /// One step that ends the episode for a reason of the environment's own (`kind`, one of its
    /// failure kinds: the ant entering a wall, leaving the arena or falling over).
    pub fn fail(&mut self, grid: &Grid, kind: &'static str) -> StepInfo {
        assert!(!self.done(), "stepping an episode that has ended");
        let subgoal_index = self.subgoal_index();
        let subgoal = self.labels[subgoal_index];
        self.status = Status::Failed(kind);
        self.finish_step(grid, subgoal_index, subgoal, 0.0)
    }

    /// Counts the step, truncates at T, and reports it (`subgoal_index` and `subgoal`: the
    /// subgoal pursued before it).
    fn finish_step(
        &mut self,
        grid: &Grid,
        subgoal_index: usize,
        subgoal: u8,
        reward: f32,
    ) -> StepInfo {
        self.t += 1;
        if self.status == Status::Running && self.t >= grid.max_steps {
            self.status = Status::Truncated;
        }
        StepInfo {
            reward,
            done: self.done(),
            success: self.status == Status::Success,
            truncated: self.status == Status::Truncated,
            subgoal,
            subgoal_completed: self.subgoal_index() != subgoal_index
                || self.status == Status::Success,
        }
    }

    /// Actions that do not end the episode by entering a wrong colour.
    pub fn safe_actions(&self, grid: &Grid) -> impl Iterator<Item = usize> + '_ {
        let grid = grid.clone();
        (0..ACTIONS).filter(move |&a| {
            let next = grid.destination(&self.layout, self.agent, a);
            next == self.agent
                || grid
                    .colour_of(self.layout.cells[next as usize])
                    .is_none_or(|c| c == self.target())
        })
    }
}
