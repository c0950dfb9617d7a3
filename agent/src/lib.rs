//! Guided cost learning (Finn, Levine & Abbeel 2016): a neural cost learned from demonstrations
//! by sample-based MaxEnt IOC, interleaved with guided policy search under unknown dynamics
//! (Levine & Abbeel 2014, the paper's App. A); its sampler and its files.
//!
//! # Layout
//! Numerics (no I/O):
//! - [`policy`]: time-varying linear-Gaussian policies `N(K_t x + k_t, Σ_t)`, their
//!   log-likelihood, conversion to and from the wire controller, initializations.
//! - [`sample`]: the N trajectories of one condition, built from rollouts.
//! - [`dynamics`]: per-timestep linear-Gaussian fit with a normal-inverse-Wishart prior, the GMM
//!   fitted by EM that the prior comes from, and the initial-state distribution.
//! - [`cost`]: per-timestep quadratizations (`l, lx, lu, lxx, luu, lux`) of quadratic,
//!   distance, summed, Nav2D and neural costs (`cost::neural`: `‖A f_θ(x) + b‖² + w_u‖u‖²`
//!   in burn and in `f64`, exact ReLU Jacobians), the averaged quadratic model the LQR uses, and
//!   the true cost of a task rebuilt from its handshake.
//! - [`traj_opt`]: the KL-constrained MaxEnt LQR (backward/forward passes, trajectory KL, the η
//!   search) and the step-size rule.
//! - [`ioc`]: the importance-weighted IOC objective with its regularizers, Adam, the cost update
//!   (Algorithm 2).
//! - [`consistency`]: the paper's Appendix B evaluation.
//! - [`stats`]: mean, sd and 95% intervals over seeds, paired comparisons (the experiments' claims).
//!
//! The three loops, in [`algorithm`]: [`algorithm::traj_opt`] (one policy-step iteration for
//! every condition, GPS `AlgorithmTrajOpt`), [`algorithm::optimize`] (`gcl optimize`: under a
//! known cost) and [`algorithm::gcl`](mod@algorithm::gcl) (`gcl train`: Algorithm 1).
//!
//! Around them:
//! - [`sampler`]: trajectories from an env address (`local:`, `grpc://`, `zenoh:`, `spawn:`),
//!   the only networking.
//! - [`run`]: the run folder (settings and the resume check, metrics, the one atomic write).
//! - [`io`]: demonstrations, checkpoints and the safetensors files they are.
//! - [`report`]: the PNG figures of run folders (`report::plot`) and Markdown tables
//!   (`report::table`).
//! - [`commands`]: what each `gcl` command does, from typed arguments.
//! - [`bench`](mod@bench): timings (`gcl bench`, `gcl bench-train`).
//! - [`error`]: the one error enum.
//!
//! `docs/agent.md` has the same map as one table.
//!
//! Names follow GPS (`Fm`, `fv`, `dyn_covar`, `cc/cv/Cm`, `kl_step`, `step_mult`, `eta`).

// Index loops mirror the formulas (and the GPS code) term by term; iterator chains over
// several arrays at once would hide which index is which.
#![allow(clippy::needless_range_loop)]

pub mod algorithm;
pub mod bench;
pub mod commands;
pub mod consistency;
pub mod cost;
pub mod dynamics;
pub mod error;
pub mod io;
pub mod ioc;
mod linalg;
pub mod policy;
pub mod report;
pub mod run;
pub mod sample;
pub mod sampler;
pub mod stats;
pub mod traj_opt;

pub use error::{Error, Result};

#[cfg(test)]
mod tests;
