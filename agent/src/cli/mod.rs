//! The guided-cost-learning commands of the `gcl` binary.

pub(crate) mod bench;
pub(crate) mod consistency;
pub(crate) mod demo;
pub(crate) mod train;

use std::path::Path;

use anyhow::{Context, Result};

/// Writes `dir/name` atomically: a temporary file beside it, renamed over it, so that a kill
/// leaves the old file or the new one, never a part.
pub(crate) fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> Result<()> {
    let tmp = dir.join(format!(".{name}.tmp"));
    std::fs::write(&tmp, bytes)
        .and_then(|_| std::fs::rename(&tmp, dir.join(name)))
        .with_context(|| format!("writing {}", dir.join(name).display()))
}
