//! The guided-cost-learning commands of the `gcl` binary.

pub(crate) mod bench;
pub(crate) mod consistency;
pub(crate) mod demo;
pub(crate) mod train;
