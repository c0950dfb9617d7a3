//! The commands of the `gcl` binary, each a function of typed arguments (the binary only parses
//! the command line into them): they connect to the env, run a loop of [`crate::algorithm`] into
//! a [`crate::run::RunFolder`], show a progress bar and print their results.
//!
//! - [`optimize`]: `gcl optimize` and `gcl demos` (the policy step under the true cost).
//! - [`train`]: `gcl train` and `gcl eval` (guided cost learning into a run folder).
//! - [`demo`]: `gcl demo`, the whole method on Nav2D in-process (the README's main job).
//! - [`experiment`]: `gcl experiment`, the paper's simulated experiments: runner, tables, plots.
//! - [`consistency`]: `gcl consistency`, the paper's Appendix B evaluation.

pub mod consistency;
pub mod demo;
pub mod experiment;
pub mod optimize;
pub mod train;
