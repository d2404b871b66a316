//! Analysis of a finished sweep: the last step of the data flow (docs/analysis.md). It reads a
//! sweep store's index, aggregates runs over seeds per condition, fits the rate–distortion
//! frontier, checks the paper's claims and writes the report with its SVG plots.

pub mod claims;
pub mod frontier;
pub mod plot;
pub mod report;
pub mod runs;
pub mod table;
