//! The shortest-path expert (docs/paper.md, "Expert data"): optimal at ε = 0, never suicidal at
//! ε > 0.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tempo::Config;
use tempo::config::Preset;
use tempo::env::grid::expert::{GridExpert, demonstrate};
use tempo::env::grid::{Episode, Grid, Layout, WRONG_COLOUR};
use tempo::env::tasks::{GRID_POST, GRID_PRETRAIN};
use tempo::env::{LayoutStats, Status};

fn grid() -> Grid {
    Grid::new(&Config::preset(Preset::Paper).env)
}

#[test]
fn clean_expert_completes_every_task_along_a_shortest_path() {
    let grid = grid();
    let expert = GridExpert { epsilon: 0.0 };
    let mut tasks: Vec<Vec<u8>> = GRID_PRETRAIN.iter().map(|t| t.to_vec()).collect();
    tasks.push(GRID_POST.to_vec());
    for (k, task) in tasks.iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(100 + k as u64);
        let mut stats = LayoutStats::default();
        for _ in 0..1000 {
            let t = demonstrate(&grid, task, k as u16, expert, &mut rng, &mut stats).unwrap();
            assert_eq!(t.outcome, Status::Success, "task {task:?}");
            // Replay the layout to get the BFS length of the whole task.
            let layout = Layout::from_cells(&grid, t.cells.clone(), t.positions[0]).unwrap();
            assert_eq!(
                t.len(),
                grid.shortest_completion(&layout, task).unwrap(),
                "task {task:?}"
            );
        }
    }
}

#[test]
fn noisy_expert_never_enters_a_wrong_colour() {
    let grid = grid();
    for epsilon in [0.1, 0.5, 0.9] {
        let expert = GridExpert { epsilon };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut stats = LayoutStats::default();
        let mut noisy_longer = 0;
        for i in 0..800 {
            let task = GRID_PRETRAIN[i % 16].to_vec();
            let t = demonstrate(&grid, &task, 0, expert, &mut rng, &mut stats).unwrap();
            assert_ne!(t.outcome, Status::Failed(WRONG_COLOUR), "ε = {epsilon}");
            noisy_longer += (t.outcome == Status::Truncated) as usize;
        }
        if epsilon == 0.9 {
            assert!(noisy_longer > 0, "at ε = 0.9 some episodes run out of time");
        }
    }
}

#[test]
fn ties_are_broken_uniformly_among_shortest_moves() {
    // An empty corner-to-corner route has two optimal first moves; both must be used about equally.
    let grid = Grid {
        size: 4,
        colours: 1,
        walls: 0,
        max_steps: 100,
    };
    let mut cells = vec![0u8; 16];
    cells[15] = 1;
    let layout = Layout {
        cells,
        colour_cells: vec![15],
        start: 0,
    };
    let ep = Episode::new(layout, vec![0]);
    let (optimal, dist) = GridExpert::optimal_actions(&grid, &ep);
    assert_eq!(dist, 6);
    assert_eq!(optimal, vec![1, 2]);
    let expert = GridExpert { epsilon: 0.0 };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let rights = (0..4000)
        .filter(|_| expert.act(&grid, &ep, &mut rng) == 1)
        .count();
    assert!(
        (1800..2200).contains(&rights),
        "{rights} of 4000 went right"
    );
}
