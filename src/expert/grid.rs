//! The gridworld shortest-path expert (PAPER.md §2, App. C.1.1).
//!
//! "Dynamic programming gives the stochastic policy that solves the shortest-path problem": from
//! the BFS distance map to the next target — walls and every other colour are obstacles, since
//! entering another colour ends the episode — the expert samples uniformly among the actions that
//! lie on a shortest path (PAPER.md open question 16). With probability ε it instead takes a
//! uniformly random action among those that do not end the episode by entering a wrong colour
//! (ε = 0 for D*). It also never takes a random step that strands the agent: standing on a colour
//! it just visited, a step into a pocket walled off by that colour would leave the next target
//! unreachable (re-entering the colour would end the episode), so such steps are excluded too.

use crate::env::grid_pinpad::{ACTIONS, Episode, Grid, UNREACHABLE};
use rand::Rng;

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
