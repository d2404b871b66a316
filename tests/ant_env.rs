//! Ant-pinpad's rules, observation, expert and datasets (src/env/ant/): every termination rule,
//! visit-on-entry, the observation's layout and symlog, determinism of a seeded batch, the
//! expert's success on a fixed seed set, and datasets' round trip and damage errors.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tempo::config::Preset;
use tempo::data::{Kind, read_mcap, write_mcap};
use tempo::env::ant::body::JOINTS;
use tempo::env::ant::obs::{self, PROPRIO, symlog};
use tempo::env::ant::{AntEpisode, AntPinpad, AntState, Arena, ExpertPolicy, STATE_DIM};
use tempo::env::grid::Layout;
use tempo::env::{
    Actions, EnvConfig, EnvKind, Environment, LayoutStats, ObsEncoding, Policy, Rules, Status,
};
use tempo::stages::Config;

fn arena() -> Arena {
    Arena::new(&EnvConfig::ant())
}

/// A 4×4 layout (row-major): colours 0–3 in cells 0, 3, 12, 15 (the corners), the wall in 5.
fn layout(arena: &Arena, start: u16) -> Layout {
    let mut cells = vec![0u8; 16];
    for (c, &cell) in [0usize, 3, 12, 15].iter().enumerate() {
        cells[cell] = 1 + c as u8;
    }
    cells[5] = 1 + 4; // wall 0
    Layout::from_cells(&arena.grid, cells, start).unwrap()
}

/// The ant standing still at the centre of `cell`.
fn at_cell(arena: &Arena, cell: u16) -> AntState {
    let [x, y] = arena.centre(cell);
    AntState::rest(x, y, 0.0)
}

/// Moves the ant's torso to (x, y, z), keeping the rest of its state, then takes one step with
/// zero controls.
fn teleport_and_step(arena: &Arena, ep: &mut AntEpisode, x: f32, y: f32, z: f32) -> Status {
    let mut s = ep.ant.state();
    s.position = [x, y, z];
    s.linvel = [0.0; 3];
    ep.ant.set_state(&s);
    ep.step(arena, &[0.0; JOINTS]);
    ep.status()
}

#[test]
fn the_arena_maps_points_to_cells_row_major_from_the_top() {
    let a = arena();
    assert_eq!(a.half(), 3.5);
    assert_eq!(a.cell_at(-3.4, 3.4), Some(0));
    assert_eq!(a.cell_at(3.4, 3.4), Some(3));
    assert_eq!(a.cell_at(-3.4, -3.4), Some(12));
    assert_eq!(a.cell_at(3.6, 0.0), None);
    assert_eq!(a.cell_at(0.0, -3.6), None);
    for cell in 0..16 {
        let [x, y] = a.centre(cell);
        assert_eq!(a.cell_at(x, y), Some(cell));
    }
}

#[test]
fn entering_a_wall_cell_ends_the_episode() {
    let a = arena();
    let mut ep = AntEpisode::new(&a, layout(&a, 6), vec![0, 1], &at_cell(&a, 6));
    let [x, y] = a.centre(5);
    assert_eq!(
        teleport_and_step(&a, &mut ep, x, y, 0.6),
        Status::Failed("wall")
    );
}

#[test]
fn leaving_the_arena_ends_the_episode() {
    let a = arena();
    let mut ep = AntEpisode::new(&a, layout(&a, 4), vec![0, 1], &at_cell(&a, 4));
    assert_eq!(
        teleport_and_step(&a, &mut ep, -3.7, 1.0, 0.6),
        Status::Failed("out_of_bounds")
    );
}

#[test]
fn a_torso_outside_the_height_range_ends_the_episode() {
    let a = arena();
    // Above 1 m (a jump), and below 0.2 m (the torso's sphere alone is 0.25 m in radius, so
    // only a torso under the floor, where no contact reaches it, gets there).
    for z in [1.5, -2.0] {
        let mut ep = AntEpisode::new(&a, layout(&a, 6), vec![0, 1], &at_cell(&a, 6));
        let [x, y] = a.centre(6);
        assert_eq!(
            teleport_and_step(&a, &mut ep, x, y, z),
            Status::Failed("fell"),
            "z {z}"
        );
    }
}

#[test]
fn entering_a_colour_that_is_not_next_ends_the_episode() {
    let a = arena();
    let mut ep = AntEpisode::new(&a, layout(&a, 6), vec![0, 1], &at_cell(&a, 6));
    let [x, y] = a.centre(3); // colour 1, but 0 is next
    assert_eq!(
        teleport_and_step(&a, &mut ep, x, y, 0.6),
        Status::Failed("wrong_colour")
    );
}

#[test]
fn a_colour_is_visited_on_entry_from_another_cell_only() {
    let a = arena();
    let mut ep = AntEpisode::new(&a, layout(&a, 1), vec![0, 0, 1], &at_cell(&a, 1));
    let [x0, y0] = a.centre(0);
    // Entering colour 0 from cell 1 visits it; moving within it does not visit it again.
    assert_eq!(teleport_and_step(&a, &mut ep, x0, y0, 0.6), Status::Running);
    assert_eq!(ep.episode.progress, 1);
    assert_eq!(
        teleport_and_step(&a, &mut ep, x0 + 0.3, y0 - 0.3, 0.6),
        Status::Running
    );
    assert_eq!(ep.episode.progress, 1);
    // Leaving and coming back is a second visit: colour 0 is next again here.
    let [x1, y1] = a.centre(1);
    assert_eq!(teleport_and_step(&a, &mut ep, x1, y1, 0.6), Status::Running);
    assert_eq!(teleport_and_step(&a, &mut ep, x0, y0, 0.6), Status::Running);
    assert_eq!(ep.episode.progress, 2);
    let [x3, y3] = a.centre(3);
    assert_eq!(teleport_and_step(&a, &mut ep, x3, y3, 0.6), Status::Success);
}

#[test]
fn episodes_are_truncated_after_t_control_steps() {
    let mut cfg = EnvConfig::ant();
    cfg.max_steps = 7;
    let a = Arena::new(&cfg);
    let mut ep = AntEpisode::new(&a, layout(&a, 6), vec![0, 1], &at_cell(&a, 6));
    for _ in 0..7 {
        assert_eq!(ep.status(), Status::Running);
        ep.step(&a, &[0.0; JOINTS]);
    }
    assert_eq!(ep.status(), Status::Truncated);
    assert_eq!(ep.episode.t, 7);
}

#[test]
fn the_observation_has_the_documented_layout() {
    let a = arena();
    let l = layout(&a, 6);
    assert_eq!(obs::obs_dim(&a), 41);
    assert_eq!(a.obs_dim(ObsEncoding::Paper), 41);
    let mut s = at_cell(&a, 6);
    s.position[0] += 0.4;
    s.position[1] -= 0.2;
    s.linvel = [2.0, -3.0, 0.0];
    s.joint_vels[0] = -10.0;
    let mut o = vec![0.0; 41];
    obs::write(&a, &l.cells, &s, &mut o);
    // Proprioception with symlog: z, quaternion, angles, velocities.
    assert_eq!(o[0], symlog(s.position[2]));
    assert_eq!(o[1], symlog(1.0));
    assert_eq!(o[13], symlog(2.0));
    assert_eq!(o[14], -(4f32.ln()));
    assert_eq!(o[19], -(11f32.ln()));
    assert!((symlog(-10.0) + 11f32.ln()).abs() < 1e-6 && symlog(0.0) == 0.0);
    // Global position over half the arena.
    let [x, y] = [s.position[0], s.position[1]];
    assert_eq!(o[PROPRIO], x / 3.5);
    assert_eq!(o[PROPRIO + 1], y / 3.5);
    // Colours 0..3 then the wall, each its cell centre relative to the torso over the side.
    for (k, cell) in [0u16, 3, 12, 15, 5].into_iter().enumerate() {
        let [cx, cy] = a.centre(cell);
        assert_eq!(o[PROPRIO + 2 + 2 * k], (cx - x) / 7.0, "entry {k}");
        assert_eq!(o[PROPRIO + 3 + 2 * k], (cy - y) / 7.0, "entry {k}");
    }
    // The position within the cell over half a cell.
    let local = [o[39], o[40]];
    assert!((local[0] - 0.4 / 0.875).abs() < 1e-5 && (local[1] + 0.2 / 0.875).abs() < 1e-5);
}

/// Runs a seeded batch under the expert for `steps` and returns every observation.
fn rollout(seed: u64, steps: usize) -> Vec<u32> {
    let a = arena();
    let tasks = a.tasks("pretrain").unwrap();
    let mut env = AntPinpad::new(a, tasks, 3, seed).unwrap();
    let mut expert = ExpertPolicy::new(0.1, seed);
    expert.reset(3);
    let mut actions = Actions::zeros(env.action_space(), 3);
    let mut obs = vec![0.0; 3 * env.obs_dim()];
    let mut out = Vec::new();
    for _ in 0..steps {
        expert.act(&env, &[], &[true; 3], &mut actions);
        env.step(&actions);
        env.reset_done().unwrap();
        env.write_all_obs(&mut obs);
        out.extend(obs.iter().map(|v| v.to_bits()));
    }
    out
}

#[test]
fn the_same_seed_gives_the_same_episodes_bit_for_bit_on_any_number_of_threads() {
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let a = one.install(|| rollout(4, 60));
    let b = two.install(|| rollout(4, 60));
    assert_eq!(a, b);
    assert_ne!(a, rollout(5, 60), "another seed gives other episodes");
}

/// The expert's success over `n` episodes of `tasks`, each on its own seed.
fn expert_success(tasks: &str, n: u64) -> f64 {
    let a = arena();
    let tasks = a.tasks(tasks).unwrap();
    let wins: Vec<bool> = (0..n)
        .map(|i| {
            let mut rng = ChaCha8Rng::seed_from_u64(7_000 + i);
            let task = &tasks[i as usize % tasks.len()];
            let t = a
                .demonstrate(task, 0, 0.0, &mut rng, &mut LayoutStats::default())
                .unwrap();
            t.outcome == Status::Success
        })
        .collect();
    wins.iter().filter(|&&w| w).count() as f64 / n as f64
}

/// The paper's expert: 0.8 on the pretraining tasks, 0.7 on the post-training task (App. C.1.1).
/// 64 seeds each here; the closing measurement over 512 is in docs/environments.md.
#[test]
fn the_expert_meets_the_papers_success_rates() {
    let pre = expert_success("pretrain", 64);
    assert!(pre >= 0.8, "pretraining success {pre}");
    let post = expert_success("post", 64);
    assert!(post >= 0.7, "post-training success {post}");
}

fn ant_config() -> Config {
    let mut c = Config::preset_for(Preset::Ci, EnvKind::Ant);
    c.data.episodes_per_task = 1;
    c.data.star_episodes_per_task = 1;
    c.data.trace_episodes = 2;
    c.validate().unwrap();
    c
}

#[test]
fn an_ant_dataset_round_trips_through_mcap() {
    let c = ant_config();
    let d = tempo::stages::data::generate(&c, Kind::D).unwrap();
    assert_eq!(d.trajectories.len(), 16);
    let rules = c.env.rules();
    for t in &d.trajectories {
        rules.check(t).unwrap();
        assert_eq!(t.states.len(), (t.len() + 1) * STATE_DIM);
        assert_eq!(t.controls.len(), t.len() * JOINTS);
    }
    // A layout without its wall (or with a colour twice) is refused.
    let mut bad = d.trajectories[0].clone();
    let wall = 1 + 4;
    bad.cells
        .iter_mut()
        .filter(|c| **c == wall)
        .for_each(|c| *c = 0);
    assert!(rules.check(&bad).unwrap_err().contains("wall"));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("D.mcap");
    write_mcap(&path, &d, c.data.trace_episodes).unwrap();
    let back = read_mcap(&path).unwrap();
    assert_eq!(back.trajectories, d.trajectories);
    assert_eq!(back.meta.env, c.env);
    // The observation of a recorded step is the live one's.
    let t = &back.trajectories[0];
    let mut o = vec![0.0; rules.obs_dim(ObsEncoding::Paper)];
    rules.write_obs(t, 0, ObsEncoding::Paper, &mut o);
    assert!(o.iter().all(|v| v.is_finite()));
    // The trace channel carries the torso's position and heading.
    let trace = tempo::data::mcap_io::read_json_trace(&path, "/trace")
        .unwrap()
        .unwrap();
    for key in ["x", "y", "z", "yaw", "subgoal"] {
        assert!(trace[0].get(key).is_some(), "trace has no `{key}`");
    }
}

#[test]
fn a_damaged_ant_dataset_is_refused_with_a_clear_error() {
    let c = ant_config();
    let d = tempo::stages::data::generate(&c, Kind::DStar).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("Dstar.mcap");
    write_mcap(&path, &d, 0).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = format!("{:#}", read_mcap(&cut).unwrap_err());
    assert!(err.contains("cut.mcap"), "{err}");
    // Refuses to overwrite.
    assert!(write_mcap(&path, &d, 0).is_err());
}

#[test]
fn the_ant_refuses_the_egocentric_encoding_naming_the_key() {
    let mut c = Config::preset_for(Preset::Ci, EnvKind::Ant);
    c.base.obs = ObsEncoding::Egocentric;
    let err = c.validate().unwrap_err().to_string();
    assert!(err.contains("base.obs"), "{err}");
}

/// A batch of recorded ant trajectories carries their controls as the targets and as the
/// previous-action inputs, and their states' observations, so the base model trains on them.
#[test]
fn a_batch_of_ant_trajectories_holds_their_controls() {
    use tempo::data::batch::{ActionTargets, InputSpec, SeqBatch};
    let c = ant_config();
    let d = tempo::stages::data::generate(&c, Kind::DStar).unwrap();
    let spec = InputSpec::new(c.env.rules(), ObsEncoding::Paper, true);
    assert_eq!(spec.dim(), 41 + JOINTS);
    let b = SeqBatch::new(&d, &[0, 1], &spec);
    let ActionTargets::Vectors { dim, values } = &b.actions else {
        panic!("continuous targets");
    };
    assert_eq!(*dim, JOINTS);
    let t = &d.trajectories[1];
    let (at, s) = (b.steps + 1, 1); // sequence 1, step 1
    assert_eq!(
        values[at * JOINTS..(at + 1) * JOINTS],
        t.controls[s * JOINTS..(s + 1) * JOINTS]
    );
    let input = &b.inputs[at * spec.dim()..(at + 1) * spec.dim()];
    assert_eq!(input[41..], t.controls[(s - 1) * JOINTS..s * JOINTS]);
    let mut o = vec![0.0; 41];
    c.env.rules().write_obs(t, s, ObsEncoding::Paper, &mut o);
    assert_eq!(input[..41], o[..]);
}
