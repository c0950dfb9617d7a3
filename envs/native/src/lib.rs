//! Rust-native gymwire environments: the embedded default, needing no Python.
//!
//! # Layout
//! - [`point_mass`]: the second-order point mass (integrator, options, seeding, snapshots) as
//!   one env generic over a [`point_mass::Task`], and the task of the paper's consistency
//!   evaluation (`PointMass-v0`).
//! - [`nav2d`]: the 2D-navigation task, whose true cost has structure: an obstacle between the
//!   start region and the goal (`Nav2D-v0`).
//! - [`render`]: a small software rasterizer for `rgb_array` frames.
//!
//! [`registry`] returns both, wrapped as `gymnasium.make` would (order enforcing, time limit).

pub mod nav2d;
pub mod point_mass;
pub mod render;

use std::sync::Arc;

use gymwire_proto::Registry;

/// A registry with `PointMass-v0` (the default) and `Nav2D-v0`.
pub fn registry() -> Registry {
    let mut r = Registry::new();
    r.register(Arc::new(point_mass::TaskFactory(point_mass::PointMassTask)));
    r.register(Arc::new(point_mass::TaskFactory(nav2d::Nav2DTask::default())));
    r
}
