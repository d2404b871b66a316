//! Evaluation rollouts: the expert is the ceiling, random play the floor, and task-agnostic
//! scoring is what makes a task-blind imitator measurable.

use tempo::Config;
use tempo::config::Preset;
use tempo::data::batch::InputSpec;
use tempo::env::tasks::{GRID_POST, GRID_PRETRAIN};
use tempo::env::{ObsEncoding, Policy};
use tempo::eval::{RandomPolicy, RolloutSpec, rollout};

fn spec(tasks: Vec<Vec<u8>>, task_agnostic: bool) -> RolloutSpec {
    RolloutSpec {
        input: InputSpec::new(
            Config::preset(Preset::Paper).env.rules(),
            ObsEncoding::Paper,
            true,
        ),
        tasks,
        task_agnostic,
        episodes: 300,
        batch: 128,
        seed: 4,
    }
}

fn expert(seed: u64) -> Box<dyn Policy> {
    Config::preset(Preset::Paper).env.rules().expert(0.0, seed)
}

fn pretrain() -> Vec<Vec<u8>> {
    GRID_PRETRAIN.iter().map(|t| t.to_vec()).collect()
}

#[test]
fn expert_is_perfect_and_random_play_is_near_zero() {
    let s = rollout(&spec(pretrain(), true), expert(0).as_mut()).unwrap();
    assert_eq!(s.success_rate, 1.0);
    assert_eq!(s.episodes, 300);
    for label in 0..4 {
        assert_eq!(s.pair_rate(label), Some(1.0));
    }
    let post = rollout(&spec(vec![GRID_POST.to_vec()], false), expert(0).as_mut()).unwrap();
    assert_eq!(post.success_rate, 1.0);
    assert_eq!(post.transitions.len(), 4, "01→23, 23→45, 45→67, 67→01");
    let r = rollout(&spec(pretrain(), true), &mut RandomPolicy::new(0)).unwrap();
    assert!(r.success_rate < 0.01, "{}", r.success_rate);
    assert!(r.failure_rate("wrong_colour") > 0.5);
    assert!(
        (r.success_rate + r.failure_rate("wrong_colour") + r.truncated_rate - 1.0).abs() < 1e-12
    );
}

#[test]
fn rollouts_are_seeded() {
    let a = rollout(&spec(pretrain(), true), &mut RandomPolicy::new(3)).unwrap();
    let b = rollout(&spec(pretrain(), true), &mut RandomPolicy::new(3)).unwrap();
    assert_eq!(a, b);
}

#[test]
fn the_chain_counts_where_episodes_break_off() {
    // The expert completes all six subgoals of the post task in every episode.
    let post = rollout(&spec(vec![GRID_POST.to_vec()], false), expert(0).as_mut()).unwrap();
    assert_eq!(post.chain, vec![(300, 300); 6]);
    // Random play breaks off early: each position is reached only by episodes that completed
    // the one before, and completed only where it was started.
    let r = rollout(
        &spec(vec![GRID_POST.to_vec()], false),
        &mut RandomPolicy::new(2),
    )
    .unwrap();
    assert!(!r.chain.is_empty() && r.chain[0].0 <= 300, "{:?}", r.chain);
    for (k, &(started, completed)) in r.chain.iter().enumerate() {
        assert!(completed <= started, "{:?}", r.chain);
        if k > 0 {
            assert!(started <= r.chain[k - 1].1, "{:?}", r.chain);
        }
    }
    let started: usize = r.pairs.values().map(|p| p.0).sum();
    assert_eq!(started, r.chain.iter().map(|c| c.0).sum::<usize>());
}
