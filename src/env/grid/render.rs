//! Text rendering of a gridworld-pinpad episode, for `tempo env show`.

use super::expert::GridExpert;
use super::rules::{ARROWS, Episode, Grid};
use crate::env::LayoutStats;
use crate::env::tasks::{self, Task};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The grid as text: `@` agent, `#` wall, a digit per colour (upper-case letters past 9),
/// `.` empty; colours already visited in the task are shown in brackets in the legend line.
pub fn grid_text(grid: &Grid, episode: &Episode) -> String {
    let mut s = String::new();
    for r in 0..grid.size {
        for c in 0..grid.size {
            let cell = (r * grid.size + c) as u16;
            let code = episode.layout.cells[cell as usize];
            let ch = if cell == episode.agent {
                '@'
            } else if grid.is_wall(code) {
                '#'
            } else if let Some(colour) = grid.colour_of(code) {
                colour_char(colour)
            } else {
                '.'
            };
            s.push(ch);
            s.push(' ');
        }
        s.pop();
        s.push('\n');
    }
    s
}

/// The task with the visited prefix in brackets, e.g. `[0-1]-4-5-0-1`.
pub fn progress_text(episode: &Episode) -> String {
    let (done, todo) = episode.task.split_at(episode.progress);
    let fmt = |t: &[u8]| {
        t.iter()
            .map(|&c| colour_char(c).to_string())
            .collect::<Vec<_>>()
            .join("-")
    };
    match (done.is_empty(), todo.is_empty()) {
        (true, _) => fmt(todo),
        (false, true) => format!("[{}]", fmt(done)),
        (false, false) => format!("[{}]-{}", fmt(done), fmt(todo)),
    }
}

fn colour_char(colour: u8) -> char {
    char::from_digit(colour as u32, 36).map_or('?', |c| c.to_ascii_uppercase())
}

/// One expert episode of `task` on a layout drawn from `seed`, as text: the grid before the
/// first step and after every step, with the action, the subgoal pursued and the progress.
pub fn episode_text(grid: &Grid, task: Task, seed: u64, epsilon: f64) -> anyhow::Result<String> {
    use std::fmt::Write;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut stats = LayoutStats::default();
    let layout = grid.sample_layout(&task, &mut rng, &mut stats)?;
    let mut episode = Episode::new(layout, task);
    let expert = GridExpert { epsilon };
    let mut s = String::new();
    writeln!(
        s,
        "task {} on a {g}×{g} grid ({} layouts rejected before this one); @ agent, # wall, digits colours",
        tasks::format_task(&episode.task),
        stats.blocked + stats.too_long,
        g = grid.size
    )?;
    writeln!(
        s,
        "\nt = 0   next {}   subgoal {}",
        progress_text(&episode),
        episode.subgoal()
    )?;
    s.push_str(&grid_text(grid, &episode));
    while !episode.done() {
        let action = expert.act(grid, &episode, &mut rng);
        let info = episode.step(grid, action);
        writeln!(
            s,
            "\nt = {:<3} {} {}   subgoal {}{}   reward {}",
            episode.t,
            ARROWS[action],
            progress_text(&episode),
            info.subgoal,
            if info.subgoal_completed {
                " (completed)"
            } else {
                ""
            },
            info.reward
        )?;
        s.push_str(&grid_text(grid, &episode));
    }
    writeln!(s, "\nended after {} steps: {:?}", episode.t, episode.status)?;
    Ok(s)
}
