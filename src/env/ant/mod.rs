//! Ant-pinpad (App. A.2): the classic MuJoCo ant on a plane divided into the cells of a
//! pinpad. [`body`] is the physics (the quadruped as a rapier multibody, stepped by torques),
//! [`pinpad`] the rules on top of the grid's, [`obs`] the observation, [`gait`] a closed-loop
//! trot, [`expert`] the demonstrator that walks the grid's shortest path with it, and
//! [`AntPinpad`] a batch of episodes. [`Arena`] implements [`Rules`]. docs/environments.md
//! ("Ant-pinpad") describes the model and the choices the paper leaves open.

mod batch;
pub mod body;
pub mod expert;
pub mod gait;
pub mod obs;
pub mod pinpad;

pub use batch::{AntPinpad, ExpertPolicy};
pub use body::{Ant, AntState, JointLimits, STATE_DIM, Solver};
pub use pinpad::{AntEpisode, Arena};

use crate::env::grid::{Layout, render};
use crate::env::tasks::{self, ANT_POST, ANT_PRETRAIN, Task};
use crate::env::{
    ActionSpace, Environment, Episodes, LayoutStats, ObsEncoding, Policy, Rules, Status, Trajectory,
};
use body::JOINTS;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The ant's random streams.
pub const STREAMS: &[crate::seed::Stream] = &[batch::SLOT, batch::EXPERT];

impl Arena {
    fn check_encoding(encoding: ObsEncoding) {
        assert!(
            encoding == ObsEncoding::Paper,
            "ant-pinpad has no egocentric map: base.obs must be `paper` (the config check says so)"
        );
    }

    /// The layout a recorded trajectory was played on.
    fn layout_of(&self, t: &Trajectory) -> Layout {
        Layout::from_cells(&self.grid, t.cells.clone(), t.positions[0])
            .expect("a checked trajectory's cells hold every colour")
    }
}

impl Rules for Arena {
    fn obs_dim(&self, encoding: ObsEncoding) -> usize {
        Arena::check_encoding(encoding);
        obs::obs_dim(self)
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace::Continuous(JOINTS)
    }

    /// One abstract action per colour: "go to colour c" (App. A.2).
    fn subgoals(&self) -> usize {
        self.grid.colours
    }

    fn max_steps(&self) -> usize {
        self.grid.max_steps
    }

    /// The torso's next cell, as on the grid (the paper trains the ant's base with λ = 0, so
    /// this head is unused at its settings).
    fn next_obs_classes(&self) -> usize {
        self.grid.cells()
    }

    fn failure_kinds(&self) -> &'static [&'static str] {
        pinpad::FAILURES
    }

    fn tasks(&self, spec: &str) -> Result<Vec<Task>, String> {
        tasks::parse_tasks(spec, self.grid.colours, &ANT_PRETRAIN, &ANT_POST)
    }

    fn post_task(&self) -> Task {
        ANT_POST.to_vec()
    }

    fn subgoal_labels(&self, task: &[u8]) -> Vec<u8> {
        tasks::subgoal_labels(task, pinpad::SUBGOAL_LEN)
    }

    fn make(&self, episodes: &Episodes) -> anyhow::Result<Box<dyn Environment>> {
        anyhow::ensure!(
            episodes.encoding == ObsEncoding::Paper,
            "ant-pinpad has no egocentric map: use the paper's observation"
        );
        let mut env = AntPinpad::new(
            self.clone(),
            episodes.tasks.clone(),
            episodes.batch,
            episodes.seed,
        )?;
        if episodes.task_agnostic {
            env.set_task_agnostic(true);
            env.reset()?;
        }
        Ok(Box::new(env))
    }

    /// `epsilon` is, on the ant, the standard deviation of the Gaussian noise on the expert's
    /// controls (D: `data.epsilon`; D*: 0, the paper's "mean of the expert's Gaussian").
    fn expert(&self, epsilon: f64, seed: u64) -> Box<dyn Policy> {
        Box::new(ExpertPolicy::new(epsilon as f32, seed))
    }

    fn demonstrate(
        &self,
        task: &Task,
        task_index: u16,
        epsilon: f64,
        rng: &mut ChaCha8Rng,
        stats: &mut LayoutStats,
    ) -> anyhow::Result<Trajectory> {
        let layout = self.grid.sample_layout(task, rng, stats)?;
        let state = self.initial_state(&layout, rng);
        let cells = layout.cells.clone();
        let mut episode = AntEpisode::new(self, layout, task.clone(), &state);
        let mut pilot = expert::Pilot::new(gait::Gait::default(), &episode, epsilon as f32);
        let mut t = Trajectory {
            task: task_index,
            cells,
            positions: vec![episode.episode.agent],
            actions: Vec::new(),
            controls: Vec::new(),
            states: state.to_flat().to_vec(),
            subgoals: Vec::new(),
            switches: Vec::new(),
            outcome: Status::Truncated,
        };
        let mut previous = episode.episode.subgoal_index();
        while !episode.done() {
            let controls = pilot.controls(self, &episode, rng);
            let k = episode.episode.subgoal_index();
            t.subgoals.push(episode.episode.subgoal());
            t.switches.push(k != previous);
            previous = k;
            episode.step(self, &controls);
            t.controls.extend_from_slice(&controls);
            t.positions.push(episode.episode.agent);
            t.states.extend_from_slice(&episode.ant.state().to_flat());
        }
        t.outcome = episode.status();
        Ok(t)
    }

    fn write_obs(&self, t: &Trajectory, step: usize, encoding: ObsEncoding, out: &mut [f32]) {
        Arena::check_encoding(encoding);
        let state = AntState::from_flat(&t.states[step * STATE_DIM..(step + 1) * STATE_DIM]);
        obs::write(self, &t.cells, &state, out);
    }

    fn next_obs_class(&self, t: &Trajectory, step: usize) -> usize {
        t.positions[step + 1] as usize
    }

    fn check(&self, t: &Trajectory) -> Result<(), String> {
        let codes = 1 + self.grid.colours + self.grid.walls;
        if t.cells.len() != self.grid.cells() || t.cells.iter().any(|&c| c as usize >= codes) {
            return Err("cell codes do not fit the arena".into());
        }
        let codes = (self.grid.colours + self.grid.walls) as u8;
        if (1..=codes).any(|code| t.cells.iter().filter(|&&c| c == code).count() != 1) {
            return Err("a colour or wall is missing from the layout, or placed twice".into());
        }
        let len = t.len();
        if t.positions.is_empty() || t.positions.iter().any(|&p| p as usize >= self.grid.cells()) {
            return Err("torso cell out of range".into());
        }
        if !t.actions.is_empty() || t.controls.len() != len * JOINTS {
            return Err(format!(
                "{} controls for {len} steps of {JOINTS}",
                t.controls.len()
            ));
        }
        if t.states.len() != (len + 1) * STATE_DIM {
            return Err(format!(
                "{} state floats for {} states",
                t.states.len(),
                len + 1
            ));
        }
        if t.controls.iter().chain(&t.states).any(|v| !v.is_finite()) {
            return Err("a control or state is not finite".into());
        }
        Ok(())
    }

    fn episode_text(&self, task: Task, seed: u64, epsilon: f64) -> anyhow::Result<String> {
        use std::fmt::Write;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut stats = LayoutStats::default();
        let t = self.demonstrate(&task, 0, epsilon, &mut rng, &mut stats)?;
        let layout = self.layout_of(&t);
        let mut episode =
            crate::env::grid::Episode::with_subgoal_len(layout, task.clone(), pinpad::SUBGOAL_LEN);
        let g = self.grid.size as u16;
        let mut s = String::new();
        writeln!(
            s,
            "ant-pinpad {g}×{g}, cells of {} m, task {} (seed {seed}, control noise {epsilon}):",
            self.cell,
            tasks::format_task(&task)
        )?;
        s.push_str(&render::grid_text(&self.grid, &episode));
        writeln!(
            s,
            "cell path (row, col) at each control step where it changes:"
        )?;
        let at = |step: usize| {
            let f = &t.states[step * STATE_DIM..step * STATE_DIM + 3];
            format!("x {:+.2} y {:+.2} z {:.2}", f[0], f[1], f[2])
        };
        let cell = t.positions[0];
        writeln!(
            s,
            "  t {:>3}: ({}, {}) start, {}",
            0,
            cell / g,
            cell % g,
            at(0)
        )?;
        for step in 1..t.positions.len() {
            let (before, now) = (t.positions[step - 1], t.positions[step]);
            if now != before {
                episode.agent = before;
                let info = episode.move_to(&self.grid, now);
                writeln!(
                    s,
                    "  t {step:>3}: ({}, {}) {}, {}{}",
                    now / g,
                    now % g,
                    render::progress_text(&episode),
                    at(step),
                    if info.subgoal_completed {
                        "  subgoal done"
                    } else {
                        ""
                    }
                )?;
            }
        }
        writeln!(s, "outcome after {} steps: {:?}", t.len(), t.outcome)?;
        Ok(s)
    }
}
