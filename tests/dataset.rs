//! Datasets D and D*: generation invariants and exact MCAP round-trips.

use std::path::Path;
use tempo::Config;
use tempo::config::Preset;
use tempo::data::mcap_io::{read_json_trace, write_json_trace};
use tempo::data::{Kind, read_mcap, write_mcap};
use tempo::env::ObsEncoding;
use tempo::env::grid::{Episode, Grid, Layout, WRONG_COLOUR, obs};
use tempo::env::{Rules, Status, Trajectory};

/// Observations o_1 … o_{L+1} of a recorded trajectory as the dataset expands them.
fn observations(rules: &dyn Rules, t: &Trajectory) -> Vec<f32> {
    let dim = rules.obs_dim(ObsEncoding::Paper);
    let mut out = vec![0.0; dim * t.positions.len()];
    for (s, row) in out.chunks_mut(dim).enumerate() {
        rules.write_obs(t, s, ObsEncoding::Paper, row);
    }
    out
}

fn small() -> Config {
    let mut c = Config::preset(Preset::Ci);
    c.env = Config::preset(Preset::Paper).env; // the paper's 7×7 grid: 637-dim observations
    c.data.episodes_per_task = 12;
    c.data.star_episodes_per_task = 6;
    c.data.epsilon = 0.2;
    c.data.trace_episodes = 3;
    c
}

#[test]
fn mcap_round_trip_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    for kind in [Kind::D, Kind::DStar] {
        let d = tempo::stages::data::generate(&small(), kind).unwrap();
        let path = dir.path().join(kind.file_name());
        write_mcap(&path, &d, 3).unwrap();
        let back = read_mcap(&path).unwrap();
        assert_eq!(back, d);
        assert_eq!(
            back.trajectories.len(),
            16 * if kind == Kind::D { 12 } else { 6 }
        );
    }
}

#[test]
fn trace_channel_is_json_per_step() {
    let dir = tempfile::tempdir().unwrap();
    let d = tempo::stages::data::generate(&small(), Kind::DStar).unwrap();
    let path = dir.path().join("x.mcap");
    write_mcap(&path, &d, 2).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let mut steps = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == "/trace" {
            assert_eq!(m.channel.message_encoding, "json");
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            assert!(v["episode"].as_u64().unwrap() < 2);
            steps += 1;
        }
    }
    assert_eq!(
        steps,
        d.trajectories[0].positions.len() + d.trajectories[1].positions.len()
    );
}

#[test]
fn damaged_files_give_errors_not_panics() {
    let dir = tempfile::tempdir().unwrap();
    let d = tempo::stages::data::generate(&small(), Kind::D).unwrap();
    let path = dir.path().join("D.mcap");
    write_mcap(&path, &d, 3).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let bad = dir.path().join("bad.mcap");
    let mut cases: Vec<(String, Vec<u8>)> = vec![
        ("empty".into(), vec![]),
        (
            "not mcap".into(),
            b"hello world, definitely not an mcap file".to_vec(),
        ),
    ];
    for cut in [
        8,
        bytes.len() / 3,
        bytes.len() / 2,
        bytes.len() - 40,
        bytes.len() - 1,
    ] {
        cases.push((format!("truncated at {cut}"), bytes[..cut].to_vec()));
    }
    for at in [bytes.len() / 4, bytes.len() / 2] {
        let mut b = bytes.clone();
        for x in &mut b[at..at + 16] {
            *x ^= 0xA5;
        }
        cases.push((format!("corrupted at {at}"), b));
    }
    for (what, b) in cases {
        std::fs::write(&bad, &b).unwrap();
        let err = read_mcap(&bad).expect_err(&what);
        let msg = format!("{err:#}");
        assert!(
            msg.contains("bad.mcap"),
            "{what}: error should name the file: {msg}"
        );
    }
}

/// Flips one bit of every byte of `path` in turn (the bit cycling through the byte) and reads
/// each damaged copy with `read`: every one must be refused with an error naming the file, never
/// a panic, never read back.
fn assert_every_flip_refused<T>(path: &Path, read: impl Fn(&Path) -> anyhow::Result<T>) {
    let bytes = std::fs::read(path).unwrap();
    let bad = path.with_file_name("flipped.mcap");
    let (mut panics, mut accepted) = (Vec::new(), Vec::new());
    for at in 0..bytes.len() {
        let mut b = bytes.clone();
        b[at] ^= 1 << (at % 8);
        std::fs::write(&bad, &b).unwrap();
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read(&bad))) {
            Err(_) => panics.push(at),
            Ok(Ok(_)) => accepted.push(at),
            Ok(Err(e)) => assert!(
                format!("{e:#}").contains("flipped.mcap"),
                "byte {at}: {e:#}"
            ),
        }
    }
    assert!(
        panics.is_empty() && accepted.is_empty(),
        "of {} flips, {} panicked (first at bytes {:?}) and {} were accepted (first at {:?})",
        bytes.len(),
        panics.len(),
        &panics[..panics.len().min(5)],
        accepted.len(),
        &accepted[..accepted.len().min(5)]
    );
}

#[test]
fn every_single_bit_flip_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = Config::preset(Preset::Ci);
    c.data.episodes_per_task = 1;
    let d = tempo::stages::data::generate(&c, Kind::D).unwrap();
    let path = dir.path().join("D.mcap");
    write_mcap(&path, &d, 1).unwrap();
    assert_every_flip_refused(&path, read_mcap);
    // A trained model's JSON trace file (what `tempo inspect` and the report read).
    let trace = dir.path().join("traces.mcap");
    let rows: Vec<(u64, serde_json::Value)> = (0..20)
        .map(|i| (i * 1000, serde_json::json!({ "t": i, "beta": 0.5 })))
        .collect();
    write_json_trace(&trace, "/meta", &rows).unwrap();
    assert_every_flip_refused(&trace, |p| read_json_trace(p, "/meta"));
}

#[test]
fn writing_never_overwrites() {
    let dir = tempfile::tempdir().unwrap();
    let d = tempo::stages::data::generate(&small(), Kind::DStar).unwrap();
    let path = dir.path().join("Dstar.mcap");
    write_mcap(&path, &d, 0).unwrap();
    let before = std::fs::read(&path).unwrap();
    let err = write_mcap(&path, &d, 0).unwrap_err();
    assert!(err.to_string().contains("already exists"), "{err}");
    assert_eq!(std::fs::read(&path).unwrap(), before);
    // The data stage keeps a file made with its own settings (an interrupted run resuming) …
    let summary = tempo::stages::data::run(&small(), dir.path()).unwrap();
    assert_eq!(summary.d_star.episodes, d.trajectories.len());
    assert_eq!(std::fs::read(&path).unwrap(), before);
    // … and refuses one made with other settings, leaving it untouched.
    let mut other = small();
    other.data.seed = 1;
    let err = tempo::stages::data::run(&other, dir.path()).unwrap_err();
    assert!(err.to_string().contains("refusing to overwrite"), "{err}");
    assert_eq!(std::fs::read(&path).unwrap(), before);
}

#[test]
fn generation_is_deterministic_whatever_the_thread_count() {
    let cfg = small();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let a = one.install(|| tempo::stages::data::generate(&cfg, Kind::D).unwrap());
    let b = two.install(|| tempo::stages::data::generate(&cfg, Kind::D).unwrap());
    assert_eq!(a, b);
    let mut other = cfg.clone();
    other.data.seed += 1;
    assert_ne!(
        tempo::stages::data::generate(&other, Kind::D)
            .unwrap()
            .trajectories,
        a.trajectories
    );
}

/// A dataset's file is a function of its job (the `env` and `data` sections): the settings of
/// the stages after it, which differ between the sweep runs that share the job, and keys at the
/// value they had before they existed, leave its bytes alone, so a job run again to restore a
/// record writes the recorded file whichever run restores it.
#[test]
fn a_dataset_file_depends_only_on_its_own_sections() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = |cfg: &Config, name: &str| {
        let path = dir.path().join(name);
        write_mcap(
            &path,
            &tempo::stages::data::generate(cfg, Kind::DStar).unwrap(),
            3,
        )
        .unwrap();
        std::fs::read(path).unwrap()
    };
    let cfg = small();
    let mut later = cfg.clone();
    later.base.weight_decay = 0.5;
    later.base.seed = 7;
    later.control.actions = tempo::stages::control::Actions::Sampled;
    later.meta.kl_weight = 0.3;
    let mine = bytes(&cfg, "a.mcap");
    assert_eq!(mine, bytes(&later, "b.mcap"));
    // It keeps the two sections it was made from, and they read back as they were, even
    // against a current configuration whose own differ.
    let stored = read_mcap(&dir.path().join("a.mcap"))
        .unwrap()
        .meta
        .config_toml;
    let table: toml::Table = toml::from_str(&stored).unwrap();
    assert_eq!(
        table.keys().collect::<Vec<_>>(),
        ["env", "data"],
        "{stored}"
    );
    let mut other = cfg.clone();
    other.data.epsilon = 0.1;
    other.env.max_steps += 1;
    let back = Config::from_stored(&stored, &other).unwrap();
    assert_eq!((back.env, back.data), (cfg.env.clone(), cfg.data.clone()));
    // No key at its `since` value (the grid's `env.kind`) is written anywhere in the file.
    assert!(!mine.windows(7).any(|w| w == b"kind = "));
    assert_ne!(mine, bytes(&other, "c.mcap"));
}

#[test]
fn trajectories_replay_and_expand_to_the_env_observations() {
    let cfg = small();
    let grid = Grid::new(&cfg.env);
    for kind in [Kind::D, Kind::DStar] {
        let d = tempo::stages::data::generate(&cfg, kind).unwrap();
        for t in &d.trajectories {
            let task = d.meta.tasks[t.task as usize].clone();
            let layout = Layout::from_cells(&grid, t.cells.clone(), t.positions[0]).unwrap();
            let mut ep = Episode::new(layout, task);
            let o = observations(&grid, t);
            let dim = obs::obs_dim(ObsEncoding::Paper, &grid);
            let mut expect = vec![0.0; dim];
            let mut switches = 0;
            for step in 0..t.len() {
                obs::write(ObsEncoding::Paper, &grid, &t.cells, ep.agent, &mut expect);
                assert_eq!(&o[step * dim..(step + 1) * dim], &expect[..]);
                assert_eq!(t.subgoals[step], ep.subgoal());
                switches += t.switches[step] as usize;
                ep.step(&grid, t.actions[step] as usize);
                assert_eq!(ep.agent, t.positions[step + 1]);
            }
            assert!(ep.done());
            assert!(!t.switches[0]);
            if t.outcome == Status::Success {
                assert_eq!(switches, 2, "three subgoals, two switches");
            }
            if kind == Kind::DStar {
                assert_eq!(
                    t.outcome,
                    Status::Success,
                    "the clean expert always succeeds"
                );
            }
            assert_ne!(t.outcome, Status::Failed(WRONG_COLOUR));
        }
    }
}

#[test]
fn batches_pad_mask_and_feed_the_previous_action() {
    use tempo::data::batch::{InputSpec, Sampler, SeqBatch, split};
    let cfg = small();
    let d = tempo::stages::data::generate(&cfg, Kind::DStar).unwrap();
    let (train, val) = split(d.trajectories.len(), 0.25, 1);
    assert_eq!(val.len(), 24);
    let mut all: Vec<usize> = train.iter().chain(&val).copied().collect();
    all.sort();
    assert_eq!(all, (0..96).collect::<Vec<_>>(), "a partition");
    let spec = InputSpec::new(cfg.env.rules(), ObsEncoding::Paper, true);
    assert_eq!(spec.dim(), 637 + 4);
    let idx = [3, 10, 50];
    let b = SeqBatch::new(&d, &idx, &spec);
    let longest = idx.iter().map(|&i| d.trajectories[i].len()).max().unwrap();
    assert_eq!(b.steps, longest);
    assert_eq!(
        b.real_steps(),
        idx.iter().map(|&i| d.trajectories[i].len()).sum::<usize>()
    );
    for (row, &i) in idx.iter().enumerate() {
        let t = &d.trajectories[i];
        let o = observations(spec.rules.as_ref(), t);
        for s in 0..b.steps {
            let at = row * b.steps + s;
            let x = &b.inputs[at * spec.dim()..(at + 1) * spec.dim()];
            if s < t.len() {
                assert_eq!(&x[..637], &o[s * 637..(s + 1) * 637]);
                let prev: Vec<f32> = (0..4)
                    .map(|a| (s > 0 && t.actions[s - 1] as usize == a) as u8 as f32)
                    .collect();
                assert_eq!(&x[637..], &prev[..]);
                assert_eq!(
                    (b.actions.class(at), b.mask[at]),
                    (t.actions[s] as usize, 1.0)
                );
            } else {
                assert!(x.iter().all(|&v| v == 0.0) && b.mask[at] == 0.0);
            }
        }
    }
    // Every index comes once per epoch, and the stream is seeded.
    let mut s = Sampler::new(train.clone(), 9);
    let mut epoch: Vec<usize> = (0..8).flat_map(|_| s.next_indices(9)).collect();
    epoch.sort();
    assert_eq!(epoch, {
        let mut t = train.clone();
        t.sort();
        t
    });
    let mut a = Sampler::new(train.clone(), 9);
    let mut b2 = Sampler::new(train, 9);
    assert_eq!(a.next_indices(100), b2.next_indices(100));
}

/// The cut of sorted lengths into shards is the most balanced one and, of those, the one with the
/// least padding: checked against every cut of small random inputs.
#[test]
fn shard_cuts_are_the_most_balanced_then_the_least_padded() {
    use rand::{Rng, SeedableRng};
    use tempo::data::batch::balanced_cuts;
    let cost = |lengths: &[usize], cuts: &[usize]| {
        let runs: Vec<usize> = cuts
            .windows(2)
            .map(|w| (w[1] - w[0]) * lengths[w[1] - 1])
            .collect();
        (*runs.iter().max().unwrap(), runs.iter().sum::<usize>())
    };
    // Every cut of `len` items into `n` non-empty runs.
    fn all_cuts(
        len: usize,
        n: usize,
        from: usize,
        prefix: &mut Vec<usize>,
        out: &mut Vec<Vec<usize>>,
    ) {
        if n == 1 {
            prefix.push(len);
            out.push(prefix.clone());
            prefix.pop();
            return;
        }
        for c in from + 1..=len - (n - 1) {
            prefix.push(c);
            all_cuts(len, n - 1, c, prefix, out);
            prefix.pop();
        }
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    for _ in 0..200 {
        let len = rng.random_range(1..=9);
        let mut lengths: Vec<usize> = (0..len).map(|_| rng.random_range(1..=40)).collect();
        lengths.sort();
        let n = rng.random_range(1..=len);
        let cuts = balanced_cuts(&lengths, n);
        assert_eq!(
            (cuts[0], cuts[n], cuts.len()),
            (0, len, n + 1),
            "{lengths:?} {n}: {cuts:?}"
        );
        assert!(cuts.windows(2).all(|w| w[0] < w[1]), "empty run: {cuts:?}");
        let mut every = vec![];
        all_cuts(len, n, 0, &mut vec![0], &mut every);
        let best = every.iter().map(|c| cost(&lengths, c)).min().unwrap();
        assert_eq!(
            cost(&lengths, &cuts),
            best,
            "{lengths:?} into {n}: {cuts:?}"
        );
    }
    // More shards than items: one item each.
    assert_eq!(balanced_cuts(&[3, 5], 4), vec![0, 1, 2]);
}

/// A shard is its sequences at their own padded length: the same real steps as the batch's rows,
/// padding only up to its longest sequence; every sequence is in exactly one shard.
#[test]
fn shards_keep_every_real_step_and_drop_the_batch_padding() {
    use tempo::data::batch::{InputSpec, SeqBatch};
    let cfg = small();
    let d = tempo::stages::data::generate(&cfg, Kind::D).unwrap();
    let spec = InputSpec::new(cfg.env.rules(), ObsEncoding::Egocentric, true);
    let idx: Vec<usize> = (0..20).collect();
    let b = SeqBatch::new(&d, &idx, &spec);
    let lengths = b.lengths();
    for n in [1, 2, 3, 20] {
        let shards = b.shards(n);
        assert_eq!(shards.len(), n);
        let mut seen: Vec<usize> = shards.iter().flat_map(|(r, _)| r.clone()).collect();
        seen.sort();
        assert_eq!(seen, idx, "{n} shards");
        let share: f32 = shards.iter().map(|(_, w)| w).sum();
        assert!((share - 1.0).abs() < 1e-6, "{shards:?}");
        let padded: usize = shards
            .iter()
            .map(|(r, _)| b.gather(r))
            .map(|s| s.batch * s.steps)
            .sum();
        assert!(padded <= b.batch * b.steps);
        for (rows, w) in &shards {
            let s = b.gather(rows);
            assert_eq!(s.steps, rows.iter().map(|&r| lengths[r]).max().unwrap());
            assert_eq!(*w, s.real_steps() as f32 / b.real_steps() as f32);
            let (k, dim) = (s.steps, b.input_dim);
            for (i, &r) in rows.iter().enumerate() {
                let mine = i * k * dim..(i + 1) * k * dim;
                let theirs = r * b.steps * dim..(r * b.steps + k) * dim;
                assert_eq!(s.inputs[mine], b.inputs[theirs]);
                assert_eq!(
                    s.mask[i * k..(i + 1) * k],
                    b.mask[r * b.steps..r * b.steps + k]
                );
                assert_eq!(
                    s.subgoals[i * k..(i + 1) * k],
                    b.subgoals[r * b.steps..r * b.steps + k]
                );
            }
        }
    }
    assert!(
        b.shards(4)
            .iter()
            .map(|(r, _)| b.gather(r))
            .map(|s| s.batch * s.steps)
            .sum::<usize>()
            < b.batch * b.steps,
        "lengths {lengths:?}: sorted shards drop padding"
    );
}
