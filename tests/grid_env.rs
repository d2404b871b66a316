//! Gridworld-pinpad invariants at the paper's settings (docs/environments.md).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tempo::Config;
use tempo::config::Preset;
use tempo::env::ObsEncoding;
use tempo::env::grid::{ACTIONS, Episode, Grid, GridPinpad, Layout, WRONG_COLOUR, obs};
use tempo::env::tasks::{GRID_POST, GRID_PRETRAIN};
use tempo::env::{Actions, Environment, LayoutStats, Status};

fn paper() -> Config {
    Config::preset(Preset::Paper)
}

fn pretrain() -> Vec<Vec<u8>> {
    GRID_PRETRAIN.iter().map(|t| t.to_vec()).collect()
}

/// A hand-made 3×3 layout: colours 0 and 1, one wall, agent in the centre.
///   0 . #
///   . @ .
///   . 1 .
fn tiny() -> (Grid, Layout) {
    let grid = Grid {
        size: 3,
        colours: 2,
        walls: 1,
        max_steps: 10,
    };
    let mut cells = vec![0u8; 9];
    cells[0] = 1; // colour 0
    cells[7] = 2; // colour 1
    cells[2] = 3; // wall 0
    (
        grid,
        Layout {
            cells,
            colour_cells: vec![0, 7],
            start: 4,
        },
    )
}

const UP: usize = 0;
const RIGHT: usize = 1;
const DOWN: usize = 2;
const LEFT: usize = 3;

#[test]
fn paper_observation_is_637_one_hot_with_one_agent_bit() {
    let cfg = paper();
    let mut env = GridPinpad::new(&cfg.env, pretrain(), 64, 7).unwrap();
    assert_eq!(env.obs_dim(), 637);
    let grid = env.grid.clone();
    let ch = obs::channels(&grid);
    assert_eq!(ch, 13);
    let mut o = vec![0.0; 64 * 637];
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..30 {
        env.write_all_obs(&mut o);
        for (slot, row) in o.chunks(637).enumerate() {
            assert!(row.iter().all(|&x| x == 0.0 || x == 1.0));
            let channel_sum = |c: usize| (0..49).map(|cell| row[cell * ch + c]).sum::<f32>();
            for c in 0..8 + 4 {
                assert_eq!(
                    channel_sum(c),
                    1.0,
                    "colour/wall channel {c} marks exactly one cell"
                );
            }
            assert_eq!(channel_sum(12), 1.0, "exactly one agent bit");
            let agent = (0..49).find(|&cell| row[cell * ch + 12] == 1.0).unwrap();
            assert_eq!(agent as u16, env.episode(slot).agent);
            for cell in 0..49 {
                let objects: f32 = (0..12).map(|c| row[cell * ch + c]).sum();
                assert!(objects <= 1.0, "one object or wall per cell");
            }
        }
        let actions: Vec<usize> = (0..64)
            .map(|_| rand::Rng::random_range(&mut rng, 0..ACTIONS))
            .collect();
        let done: Vec<usize> = env
            .step(&Actions::Discrete(actions.clone()))
            .iter()
            .enumerate()
            .filter(|(_, s)| s.done)
            .map(|(i, _)| i)
            .collect();
        for i in done {
            env.reset_slot(i).unwrap();
        }
    }
}

#[test]
fn egocentric_view_centres_the_agent() {
    let cfg = paper();
    let mut env = GridPinpad::new(&cfg.env, pretrain(), 16, 3).unwrap();
    env.set_encoding(ObsEncoding::Egocentric);
    let grid = env.grid.clone();
    assert_eq!(env.obs_dim(), 13 * 13 * 13);
    let mut o = vec![0.0; 16 * env.obs_dim()];
    env.write_all_obs(&mut o);
    for (slot, row) in o.chunks(env.obs_dim()).enumerate() {
        let ep = env.episode(slot);
        let (ar, ac) = (ep.agent as usize / 7, ep.agent as usize % 7);
        // Off-grid cells of the 13×13 window: 169 − 49.
        let off: f32 = (0..169).map(|w| row[w * 13 + 12]).sum();
        assert_eq!(off, 120.0);
        for (cell, &code) in ep.layout.cells.iter().enumerate() {
            let (r, c) = (cell / 7, cell % 7);
            let w = (r + 6 - ar) * 13 + (c + 6 - ac);
            for ch in 0..12 {
                let expect = (code != 0 && code as usize - 1 == ch) as u8 as f32;
                assert_eq!(row[w * 13 + ch], expect);
            }
        }
        // The same function, one observation at a time.
        let mut single = vec![0.0; env.obs_dim()];
        obs::write(
            ObsEncoding::Egocentric,
            &grid,
            &ep.layout.cells,
            ep.agent,
            &mut single,
        );
        assert_eq!(single, row);
    }
}

#[test]
fn a_colour_counts_only_when_entered_from_another_cell() {
    let (grid, layout) = tiny();
    let mut ep = Episode::new(layout, vec![0, 0]);
    ep.step(&grid, UP); // centre → (0,1)
    ep.step(&grid, LEFT); // enter colour 0
    assert_eq!(ep.progress, 1);
    ep.step(&grid, UP); // off the grid: a no-op, stays on colour 0
    ep.step(&grid, LEFT);
    assert_eq!(
        ep.progress, 1,
        "bumping the edge on a colour is not a new visit"
    );
    assert_eq!(ep.agent, 0);
    ep.step(&grid, DOWN);
    let info = ep.step(&grid, UP); // re-enter from a different cell
    assert_eq!(ep.progress, 2);
    assert!(info.success && info.done && info.reward == 1.0);
}

#[test]
fn a_wall_blocks_and_a_wrong_colour_ends_the_episode_without_reward() {
    let (grid, layout) = tiny();
    let mut ep = Episode::new(layout, vec![0, 1]);
    ep.step(&grid, UP);
    let info = ep.step(&grid, RIGHT); // into the wall at (0,2): no-op
    assert_eq!(ep.agent, 1);
    assert!(!info.done);
    ep.step(&grid, DOWN);
    let info = ep.step(&grid, DOWN); // colour 1 while 0 is next
    assert_eq!(ep.status, Status::Failed(WRONG_COLOUR));
    assert!(info.done && !info.success && info.reward == 0.0);
}

#[test]
fn truncation_at_t() {
    let (grid, layout) = tiny();
    let mut ep = Episode::new(layout, vec![0, 1]);
    ep.step(&grid, UP);
    for t in 2..=10 {
        let info = ep.step(&grid, UP); // bump the edge forever
        assert_eq!(info.done, t == 10, "step {t}");
        assert_eq!(info.truncated, t == 10);
        assert_eq!(info.reward, 0.0);
    }
    assert_eq!(ep.status, Status::Truncated);
}

#[test]
fn reward_only_on_completion_under_random_play() {
    let cfg = paper();
    let mut env = GridPinpad::new(&cfg.env, vec![vec![0, 1]], 256, 11).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (mut rewards, mut successes) = (0.0, 0);
    for _ in 0..200 {
        let actions: Vec<usize> = (0..256)
            .map(|_| rand::Rng::random_range(&mut rng, 0..ACTIONS))
            .collect();
        let infos = env.step(&Actions::Discrete(actions.clone())).to_vec();
        for (i, info) in infos.iter().enumerate() {
            rewards += info.reward;
            assert_eq!(
                info.reward == 1.0,
                info.success,
                "reward 1 exactly on success"
            );
            assert!(info.reward == 0.0 || info.done);
            if info.success {
                successes += 1;
            }
            if info.done {
                env.reset_slot(i).unwrap();
            }
        }
    }
    assert!(
        successes > 0,
        "a random walk sometimes finishes a 2-colour task"
    );
    assert_eq!(rewards, successes as f32);
}

#[test]
fn resets_place_everything_on_distinct_cells() {
    let cfg = paper();
    let grid = Grid::new(&cfg.env);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut stats = LayoutStats::default();
    for i in 0..2000 {
        let task = GRID_PRETRAIN[i % 16];
        let l = grid.sample_layout(&task, &mut rng, &mut stats).unwrap();
        let colours = l.cells.iter().filter(|&&c| (1..=8).contains(&c)).count();
        let walls = l.cells.iter().filter(|&&c| c > 8).count();
        assert_eq!((colours, walls), (8, 4));
        assert_eq!(
            l.cells[l.start as usize], 0,
            "agent starts on an empty cell"
        );
        for (c, &cell) in l.colour_cells.iter().enumerate() {
            assert_eq!(l.cells[cell as usize], c as u8 + 1);
        }
        let mut walls_seen: Vec<u8> = l.cells.iter().copied().filter(|&c| c > 8).collect();
        walls_seen.sort();
        assert_eq!(
            walls_seen,
            vec![9, 10, 11, 12],
            "each wall has its own identity"
        );
    }
    assert_eq!(stats.accepted, 2000);
}

#[test]
fn unsolvable_layouts_are_detected_counted_and_never_handed_out() {
    let mut cfg = paper();
    cfg.env.grid = 5;
    cfg.env.walls = 8;
    let grid = Grid::new(&cfg.env);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut stats = LayoutStats::default();
    for _ in 0..300 {
        let l = grid
            .sample_layout(&GRID_POST, &mut rng, &mut stats)
            .unwrap();
        assert!(grid.shortest_completion(&l, &GRID_POST).is_ok());
    }
    assert!(
        stats.blocked > 0,
        "a crowded 5×5 grid blocks paths: {stats:?}"
    );
    // A tight T rejects layouts whose shortest completion is too long.
    cfg.env.grid = 7;
    cfg.env.walls = 4;
    cfg.env.max_steps = 40;
    let grid = Grid::new(&cfg.env);
    let mut stats = LayoutStats::default();
    for _ in 0..100 {
        let l = grid
            .sample_layout(&GRID_POST, &mut rng, &mut stats)
            .unwrap();
        assert!(grid.shortest_completion(&l, &GRID_POST).unwrap() <= 40);
    }
    assert!(stats.too_long > 0, "{stats:?}");
    // A configuration no layout can satisfy is an error, not a hang.
    cfg.env.max_steps = 3;
    let grid = Grid::new(&cfg.env);
    let err = grid
        .sample_layout(&GRID_POST, &mut rng, &mut LayoutStats::default())
        .unwrap_err();
    assert!(err.to_string().contains("env.max_steps"), "{err}");
}

#[test]
fn same_seed_same_episodes_different_seed_different() {
    let cfg = paper();
    let run = |seed: u64| {
        let mut env = GridPinpad::new(&cfg.env, pretrain(), 32, seed).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut trace = Vec::new();
        let mut o = vec![0.0; 32 * 637];
        for _ in 0..50 {
            let actions: Vec<usize> = (0..32)
                .map(|_| rand::Rng::random_range(&mut rng, 0..ACTIONS))
                .collect();
            let infos = env.step(&Actions::Discrete(actions.clone())).to_vec();
            env.reset_done().unwrap();
            env.write_all_obs(&mut o);
            trace.push((infos, o.clone()));
        }
        trace
    };
    assert_eq!(run(4), run(4));
    assert_ne!(run(4), run(5));
}

#[test]
fn subgoal_labels_follow_the_colour_pairs() {
    let cfg = paper();
    let grid = Grid::new(&cfg.env);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let task = GRID_PRETRAIN[0].to_vec(); // 0-1-4-5-0-1: pairs 0, 2, 0
    let layout = grid
        .sample_layout(&task, &mut rng, &mut LayoutStats::default())
        .unwrap();
    let mut ep = Episode::new(layout, task);
    let expert = tempo::env::grid::expert::GridExpert { epsilon: 0.0 };
    let mut labels = Vec::new();
    let mut completed = 0;
    while !ep.done() {
        let a = expert.act(&grid, &ep, &mut rng);
        let info = ep.step(&grid, a);
        if labels.last() != Some(&info.subgoal) {
            labels.push(info.subgoal);
        }
        completed += info.subgoal_completed as usize;
    }
    assert_eq!(labels, vec![0, 2, 0]);
    assert_eq!(completed, 3);
}

#[test]
fn task_agnostic_episodes_accept_any_candidate_and_end_on_the_rest() {
    // 3×3: colours 0..3 around an agent in the centre.
    //   0 1 .
    //   . @ 2
    //   . 3 .
    let grid = Grid {
        size: 3,
        colours: 4,
        walls: 0,
        max_steps: 50,
    };
    let mut cells = vec![0u8; 9];
    for (colour, cell) in [(0u8, 0usize), (1, 1), (2, 5), (3, 7)] {
        cells[cell] = colour + 1;
    }
    let layout = Layout::from_cells(&grid, cells, 4).unwrap();
    let candidates: std::sync::Arc<[Vec<u8>]> = vec![vec![1, 0], vec![2, 3]].into();
    // Starting into colour 2 follows the second candidate, though the layout's task is the first.
    let mut ep = Episode::new(layout.clone(), vec![1, 0]).any_of(candidates.clone());
    let info = ep.step(&grid, RIGHT);
    assert_eq!((ep.visited(), ep.status), (&[2u8][..], Status::Running));
    // The step is labelled with the subgoal pursued before it (the layout's task's first pair);
    // the next step with the candidate's.
    assert_eq!((info.subgoal, ep.subgoal()), (0, 1));
    ep.step(&grid, LEFT);
    let info = ep.step(&grid, DOWN);
    assert!(
        info.success && info.reward == 1.0,
        "2-3 completes a candidate"
    );
    // Colour 3 first continues no candidate.
    let mut ep = Episode::new(layout.clone(), vec![1, 0]).any_of(candidates);
    ep.step(&grid, DOWN);
    assert_eq!(ep.status, Status::Failed(WRONG_COLOUR));
    // Without candidates only the task itself counts.
    let mut ep = Episode::new(layout, vec![1, 0]);
    ep.step(&grid, RIGHT);
    assert_eq!(ep.status, Status::Failed(WRONG_COLOUR));
}

#[test]
fn batch_env_can_score_task_agnostically() {
    let cfg = paper();
    let mut env = GridPinpad::new(&cfg.env, pretrain(), 64, 1).unwrap();
    env.set_task_agnostic(true);
    env.reset().unwrap();
    let expert = tempo::env::grid::expert::GridExpert { epsilon: 0.0 };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut successes = 0;
    for _ in 0..100 {
        let actions: Vec<usize> = (0..64)
            .map(|i| expert.act(&env.grid, env.episode(i), &mut rng))
            .collect();
        successes += env
            .step(&Actions::Discrete(actions.clone()))
            .iter()
            .filter(|s| s.success)
            .count();
        if (0..64).all(|i| env.episode(i).done()) {
            break;
        }
    }
    assert_eq!(
        successes, 64,
        "the expert completes its own task, which is a candidate"
    );
}
