//! Every random stream in use has a name of its own (its stage or part, and its purpose), and no
//! two streams — of any stage, purpose, layer or episode index — share a seed.

use std::collections::HashMap;
use tempo::seed::Stream;
use tempo::stages::Registry;

fn all_streams() -> Vec<Stream> {
    let mut streams: Vec<Stream> = Registry::standard()
        .stages()
        .flat_map(|s| s.streams().iter().copied())
        .collect();
    streams.extend(tempo::env::grid::STREAMS);
    streams.extend(tempo::eval::STREAMS);
    streams
}

#[test]
fn every_stage_names_its_streams_and_no_two_share_a_name() {
    let streams = all_streams();
    let registry = Registry::standard();
    for stage in registry.stages() {
        assert!(
            !stage.streams().is_empty(),
            "{} draws nothing?",
            stage.name()
        );
        for s in stage.streams() {
            assert_eq!(
                s.owner,
                stage.name(),
                "{s} is listed by stage {}",
                stage.name()
            );
        }
    }
    let mut names: Vec<String> = streams.iter().map(|s| s.to_string()).collect();
    names.sort();
    let n = names.len();
    names.dedup();
    assert_eq!(names.len(), n, "a stream name is used twice: {names:?}");
}

#[test]
fn streams_never_share_a_seed_across_stages_purposes_layers_or_episodes() {
    let mut seen: HashMap<u64, String> = HashMap::new();
    let mut put = |seed: u64, what: String| {
        if let Some(other) = seen.insert(seed, what.clone()) {
            panic!("{what} and {other} share a seed");
        }
    };
    for s in all_streams() {
        for config_seed in 0..4u64 {
            put(s.seed(config_seed, &[]), format!("{s} seed {config_seed}"));
            for layer in 0..16u64 {
                put(
                    s.seed(config_seed, &[layer]),
                    format!("{s} seed {config_seed} [{layer}]"),
                );
                for ep in 0..16u64 {
                    put(
                        s.seed(config_seed, &[layer, ep]),
                        format!("{s} seed {config_seed} [{layer}, {ep}]"),
                    );
                }
            }
        }
        // A config seed is never itself the seed of a stream (a raw seed used directly).
        for raw in 0..4u64 {
            assert_ne!(s.seed(raw, &[]), raw);
        }
    }
}
