//! The ant's expert: the grid's shortest path, walked by the trot of [`super::gait`].
//!
//! At every control step the pilot takes the cell holding the torso's centre, the BFS distances
//! to the next colour (walls and every other colour are obstacles, as on the grid), and walks
//! towards the centre of the neighbouring cell nearest the goal, chosen uniformly among ties when
//! the torso enters a cell and kept until it leaves. Two adjacent cells form a convex rectangle,
//! so the straight line from anywhere in the current cell to the next cell's centre never crosses
//! a third cell; the gait's sideways wobble (about 0.1–0.3 m) is what the cell size must absorb.
//! (Walking to each cell's centre before heading on, as the grid's agent moves, was measured
//! too: no safer, and longer, so more episodes ran out of time.) D's demonstrations add Gaussian noise to the controls (`noise`, in control
//! units); D*'s are noise-free (the paper's D* takes the mean of its expert's Gaussian).

use super::body::JOINTS;
use super::gait::{Gait, Trot, yaw};
use super::pinpad::{AntEpisode, Arena};
use crate::env::grid::{ACTIONS, UNREACHABLE};
use crate::tensor::params::normal;
use rand::Rng;

/// One episode's pilot: the gait state and the cell it is heading for.
#[derive(Clone, Debug)]
pub struct Pilot {
    trot: Trot,
    /// (the cell the torso was in when the plan was made, the neighbour it walks to).
    plan: Option<(u16, u16)>,
    /// Standard deviation of the Gaussian noise on every control.
    noise: f32,
}

impl Pilot {
    /// A pilot for an episode whose ant starts in `episode`'s current state; it holds the
    /// starting heading.
    pub fn new(gait: Gait, episode: &AntEpisode, noise: f32) -> Pilot {
        let heading = yaw(episode.ant.state().orientation);
        Pilot {
            trot: Trot::new(gait, 0.0, heading),
            plan: None,
            noise,
        }
    }

    /// The next cell on a shortest path from the torso's cell to the next colour.
    fn next_cell(&mut self, arena: &Arena, episode: &AntEpisode, rng: &mut impl Rng) -> u16 {
        let ep = &episode.episode;
        let here = ep.agent;
        if let Some((from, to)) = self.plan
            && from == here
        {
            return to;
        }
        let grid = &arena.grid;
        let dist = grid.distances_to(&ep.layout, ep.target());
        let options: Vec<u16> = (0..ACTIONS)
            .map(|a| grid.neighbour(here, a))
            .filter(|&n| n != here && dist[n as usize] != UNREACHABLE)
            .collect();
        let best = options.iter().map(|&n| dist[n as usize]).min();
        let ties: Vec<u16> = options
            .into_iter()
            .filter(|&n| Some(dist[n as usize]) == best)
            .collect();
        // A layout is accepted only if every leg is reachable, so there is always a way on.
        let to = if ties.is_empty() {
            here
        } else {
            ties[rng.random_range(0..ties.len())]
        };
        self.plan = Some((here, to));
        to
    }

    /// The controls of this control step (MuJoCo's actuator order).
    pub fn controls(
        &mut self,
        arena: &Arena,
        episode: &AntEpisode,
        rng: &mut impl Rng,
    ) -> [f32; JOINTS] {
        let state = episode.ant.state();
        let to = self.next_cell(arena, episode, rng);
        let [gx, gy] = arena.centre(to);
        let (dx, dy) = (gx - state.position[0], gy - state.position[1]);
        let r = (dx * dx + dy * dy).sqrt().max(1e-6);
        let mut c = self.trot.controls(&state, [dx / r, dy / r]);
        if self.noise > 0.0 {
            for v in &mut c {
                *v = (*v + self.noise * normal(rng)).clamp(-1.0, 1.0);
            }
        }
        c
    }
}
