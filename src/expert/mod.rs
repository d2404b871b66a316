//! Expert demonstrators (PAPER.md §2). The grid expert is analytic; the ant expert (PPO) comes
//! with the ant environment.

pub mod grid;
