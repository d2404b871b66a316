//! Task tables (the paper's Tables A1 and A2) and user-given colour sequences.
//!
//! A task is an ordered list of colours to visit. Its *abstract subgoals* are consecutive chunks
//! of `subgoal_len` colours: pairs on the grid (0-1, 2-3, …), single colours on the ant. The
//! ground-truth subgoal label of a chunk is its first colour divided by `subgoal_len`, so the grid's
//! pairs 0-1, 2-3, 4-5, 6-7 are labels 0–3.

/// Colours to visit, in order.
pub type Task = Vec<u8>;

/// Table A1: the 16 gridworld pretraining tasks (3 abstract subgoals each).
pub const GRID_PRETRAIN: [[u8; 6]; 16] = [
    [0, 1, 4, 5, 0, 1],
    [0, 1, 4, 5, 2, 3],
    [0, 1, 6, 7, 2, 3],
    [2, 3, 0, 1, 4, 5],
    [2, 3, 6, 7, 2, 3],
    [2, 3, 6, 7, 4, 5],
    [4, 5, 0, 1, 4, 5],
    [4, 5, 0, 1, 6, 7],
    [4, 5, 2, 3, 6, 7],
    [6, 7, 2, 3, 0, 1],
    [6, 7, 2, 3, 6, 7],
    [6, 7, 4, 5, 0, 1],
    [0, 1, 6, 7, 4, 5],
    [2, 3, 0, 1, 6, 7],
    [4, 5, 2, 3, 0, 1],
    [6, 7, 4, 5, 2, 3],
];

/// The gridworld post-training task: 6 abstract subgoals, every transition unseen in Table A1.
pub const GRID_POST: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 3];

/// Gridworld subgoals are colour pairs.
pub const GRID_SUBGOAL_LEN: usize = 2;

/// Table A2: the 16 ant-pinpad pretraining tasks (subgoals are single colours).
pub const ANT_PRETRAIN: [[u8; 3]; 16] = [
    [0, 3, 2],
    [1, 0, 3],
    [2, 1, 0],
    [3, 2, 1],
    [0, 2, 0],
    [0, 2, 1],
    [0, 3, 1],
    [1, 0, 2],
    [1, 3, 1],
    [1, 3, 2],
    [2, 0, 2],
    [2, 0, 3],
    [2, 1, 3],
    [3, 1, 0],
    [3, 1, 3],
    [3, 2, 0],
];

/// The ant post-training task.
pub const ANT_POST: [u8; 4] = [0, 1, 2, 3];

/// Parses a task list: `pretrain` (the environment's pretraining table), `post` (its
/// post-training task) or comma-separated colour sequences such as `0-1-2-3,4-5-6-7`; every
/// colour must be below `colours`.
pub fn parse_tasks<const N: usize>(
    spec: &str,
    colours: usize,
    pretrain: &[[u8; N]],
    post: &[u8],
) -> Result<Vec<Task>, String> {
    let spec = spec.trim();
    let tasks: Vec<Task> = match spec {
        "pretrain" => pretrain.iter().map(|t| t.to_vec()).collect(),
        "post" => vec![post.to_vec()],
        _ => spec
            .split(',')
            .map(|t| parse_task(t.trim()))
            .collect::<Result<_, _>>()?,
    };
    for task in &tasks {
        if let Some(&c) = task.iter().find(|&&c| c as usize >= colours) {
            return Err(format!(
                "task {} uses colour {c}, but the environment has only {colours} colours (0..={})",
                format_task(task),
                colours.saturating_sub(1)
            ));
        }
    }
    Ok(tasks)
}

/// Parses one task written as `0-1-4-5`.
pub fn parse_task(text: &str) -> Result<Task, String> {
    if text.is_empty() {
        return Err("empty task: write colours as 0-1-4-5".into());
    }
    text.split('-')
        .map(|c| {
            c.trim().parse::<u8>().map_err(|_| {
                format!("`{c}` in task `{text}` is not a colour index (write tasks as 0-1-4-5)")
            })
        })
        .collect()
}

/// Writes a task as `0-1-4-5`.
pub fn format_task(task: &[u8]) -> String {
    task.iter()
        .map(|c| c.to_string())
        .collect::<Vec<_>>()
        .join("-")
}

/// The abstract-subgoal labels of a task, one per chunk of `subgoal_len` colours.
pub fn subgoal_labels(task: &[u8], subgoal_len: usize) -> Vec<u8> {
    task.chunks(subgoal_len)
        .map(|chunk| chunk[0] / subgoal_len as u8)
        .collect()
}

/// The set of subgoal-to-subgoal transitions (label pairs) that occur in the given tasks, each
/// labelled by `labels` (e.g. [`Rules::subgoal_labels`](super::Rules::subgoal_labels)).
pub fn transitions<'a>(
    tasks: impl IntoIterator<Item = &'a [u8]>,
    labels: impl Fn(&[u8]) -> Vec<u8>,
) -> std::collections::BTreeSet<(u8, u8)> {
    let mut out = std::collections::BTreeSet::new();
    for task in tasks {
        let labels = labels(task);
        for w in labels.windows(2) {
            out.insert((w[0], w[1]));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_post_task_transitions_never_appear_in_pretraining() {
        let grid = |t: &[u8]| subgoal_labels(t, GRID_SUBGOAL_LEN);
        let pre = transitions(GRID_PRETRAIN.iter().map(|t| &t[..]), grid);
        let post = transitions([&GRID_POST[..]], grid);
        assert_eq!(post.len(), 4, "01→23, 23→45, 45→67, 67→01");
        assert_eq!(pre.len(), 8);
        assert!(post.is_disjoint(&pre), "{post:?} overlaps {pre:?}");
        // Every Table A1 task is three whole pairs c, c+1.
        for t in GRID_PRETRAIN {
            for pair in t.chunks(2) {
                assert_eq!(pair[1], pair[0] + 1);
                assert_eq!(pair[0] % 2, 0);
            }
        }
    }

    #[test]
    fn ant_post_task_transitions_never_appear_in_pretraining() {
        let ant = |t: &[u8]| subgoal_labels(t, 1);
        let pre = transitions(ANT_PRETRAIN.iter().map(|t| &t[..]), ant);
        let post = transitions([&ANT_POST[..]], ant);
        assert_eq!(post, [(0, 1), (1, 2), (2, 3)].into_iter().collect());
        assert!(post.is_disjoint(&pre));
        let expected: std::collections::BTreeSet<_> = [
            (0, 2),
            (0, 3),
            (1, 0),
            (1, 3),
            (2, 0),
            (2, 1),
            (3, 1),
            (3, 2),
        ]
        .into_iter()
        .collect();
        assert_eq!(pre, expected);
    }

    #[test]
    fn parse_validates_colours() {
        let parse = |spec: &str, colours| parse_tasks(spec, colours, &GRID_PRETRAIN, &GRID_POST);
        assert_eq!(parse("post", 8).unwrap()[0], GRID_POST.to_vec());
        assert_eq!(parse("pretrain", 8).unwrap().len(), 16);
        let t = parse("0-1-2-3, 6-7", 8).unwrap();
        assert_eq!(t, vec![vec![0, 1, 2, 3], vec![6, 7]]);
        let err = parse("0-1-8", 8).unwrap_err();
        assert!(err.contains("colour 8"), "{err}");
        assert!(parse("0-x", 8).unwrap_err().contains("`x`"));
        assert!(parse("post", 6).is_err(), "post uses colour 7");
    }
}
