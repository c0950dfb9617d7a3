//! The three loops, from the inside out:
//!
//! - [`traj_opt`]: one iteration of the policy step for every condition (GPS's
//!   `AlgorithmTrajOpt`): fit the dynamics to the new samples with the GMM prior, adapt the step
//!   size, run the KL-constrained MaxEnt LQR of [`crate::traj_opt`] under a given cost.
//! - [`optimize`]: the loop of `gcl optimize` and `gcl demos`: sample every condition's
//!   controller, then one [`traj_opt`] iteration under a *known* cost (the task's true cost).
//! - [`gcl`](mod@gcl): the loop of `gcl train`, guided cost learning (the paper's Algorithm 1):
//!   sample, update the *learned* cost by importance-weighted IOC ([`crate::ioc`]), then one
//!   [`traj_opt`] iteration under it.

pub mod gcl;
pub mod optimize;
pub mod traj_opt;

pub use traj_opt::{AlgorithmConfig, ConditionReport, ConditionState, TrajOptAlgorithm};
