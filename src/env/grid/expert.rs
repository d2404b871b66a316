//! The gridworld shortest-path expert (App. C.1.1; docs/environments.md, "Expert").
//!
//! "Dynamic programming gives the stochastic policy that solves the shortest-path problem": from
//! the BFS distance map to the next target — walls and every other colour are obstacles, since
//! entering another colour ends the episode — the expert samples uniformly among the actions that
//! lie on a shortest path (docs/paper.md, Q16). With probability ε it instead takes a uniformly
//! random action among those that do not end the episode by entering a wrong colour (ε = 0 for
//! D*). It also never takes a random step that strands the agent: standing on a colour
//! it just visited, a step into a pocket walled off by that colour would leave the next target
//! unreachable (re-entering the colour would end the episode), so such steps are excluded too.

use super::batch::GridPinpad;
use super::rules::{ACTIONS, Episode, Grid, UNREACHABLE};
use crate::env::tasks::Task;
use crate::env::{Actions, Environment, LayoutStats, Policy, Status, Trajectory};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The shortest-path expert with ε-noise.
#[derive(Clone, Copy, Debug)]
pub struct GridExpert {
    /// Probability of replacing the optimal action by a random safe one.
    pub epsilon: f64,
}

impl GridExpert {
    /// The actions on a shortest path to the next target from the agent's cell (never empty on a
    /// layout accepted by [`Grid::sample_layout`]), and the remaining distance.
    pub fn optimal_actions(grid: &Grid, episode: &Episode) -> (Vec<usize>, u16) {
        let dist = grid.distances_to(&episode.layout, episode.target());
        Self::optimal_given(grid, episode, &dist)
    }

    fn optimal_given(grid: &Grid, episode: &Episode, dist: &[u16]) -> (Vec<usize>, u16) {
        let mut best = UNREACHABLE;
        let mut actions = Vec::with_capacity(ACTIONS);
        for a in 0..ACTIONS {
            let next = grid.neighbour(episode.agent, a);
            if next == episode.agent {
                continue;
            }
            let d = dist[next as usize];
            if d < best {
                best = d;
                actions.clear();
            }
            if d == best && d != UNREACHABLE {
                actions.push(a);
            }
        }
        (actions, best.saturating_add(1))
    }

    /// Samples the expert's action.
    pub fn act(&self, grid: &Grid, episode: &Episode, rng: &mut impl Rng) -> usize {
        let dist = grid.distances_to(&episode.layout, episode.target());
        if self.epsilon > 0.0 && rng.random_bool(self.epsilon) {
            let safe: Vec<usize> = episode
                .safe_actions(grid)
                .filter(|&a| {
                    let next = grid.destination(&episode.layout, episode.agent, a);
                    dist[next as usize] == 0 || grid.leg_length(&dist, next).is_some()
                })
                .collect();
            return safe[rng.random_range(0..safe.len())];
        }
        let (actions, _) = Self::optimal_given(grid, episode, &dist);
        assert!(
            !actions.is_empty(),
            "expert has no path to colour {} (the layout should have been rejected)",
            episode.target()
        );
        actions[rng.random_range(0..actions.len())]
    }
}

/// Runs the expert once on a fresh layout of `task`, recording everything a dataset keeps; every
/// draw (the layout, tie-breaking, ε-actions) comes from `rng`.
pub fn demonstrate(
    grid: &Grid,
    task: &Task,
    task_index: u16,
    expert: GridExpert,
    rng: &mut ChaCha8Rng,
    stats: &mut LayoutStats,
) -> anyhow::Result<Trajectory> {
    let layout = grid.sample_layout(task, rng, stats)?;
    let cells = layout.cells.clone();
    let mut episode = Episode::new(layout, task.clone());
    let mut t = Trajectory {
        task: task_index,
        cells,
        positions: vec![episode.agent],
        actions: Vec::new(),
        controls: Vec::new(),
        states: Vec::new(),
        subgoals: Vec::new(),
        switches: Vec::new(),
        outcome: Status::Truncated,
    };
    let mut previous = episode.subgoal_index();
    while !episode.done() {
        let action = expert.act(grid, &episode, rng);
        let k = episode.subgoal_index();
        t.subgoals.push(episode.subgoal());
        t.switches.push(k != previous);
        previous = k;
        episode.step(grid, action);
        t.actions.push(action as u8);
        t.positions.push(episode.agent);
    }
    t.outcome = episode.status;
    Ok(t)
}

/// The expert as a [`Policy`] in a [`GridPinpad`]: the ceiling every model is measured against.
pub struct ExpertPolicy {
    expert: GridExpert,
    rng: ChaCha8Rng,
}

impl ExpertPolicy {
    /// The expert with ε-noise and its own tie-breaking stream.
    pub fn new(epsilon: f64, seed: u64) -> Self {
        ExpertPolicy {
            expert: GridExpert { epsilon },
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Policy for ExpertPolicy {
    fn reset(&mut self, _batch: usize) {}

    fn act(&mut self, env: &dyn Environment, _inputs: &[f32], active: &[bool], out: &mut Actions) {
        let env = env
            .as_any()
            .downcast_ref::<GridPinpad>()
            .expect("the grid expert acts in a gridworld-pinpad");
        let Actions::Discrete(out) = out else {
            panic!("the grid's actions are discrete")
        };
        for (i, a) in out.iter_mut().enumerate() {
            if active[i] {
                *a = self.expert.act(&env.grid, env.episode(i), &mut self.rng);
            }
        }
    }
}
