//! The guided-cost-learning commands of the `gcl` binary.

pub(crate) mod bench;
pub(crate) mod consistency;
pub(crate) mod demo;
pub(crate) mod experiment;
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

/// Replaces the text between the markers `<!-- MARKER:begin -->` and `<!-- MARKER:end -->` of `path` (appending the markers and
/// the text when the file has none; creating the file when it does not exist). Atomic.
pub(crate) fn write_between_markers(path: &Path, marker: &str, text: &str) -> Result<()> {
    let (begin, end) = (format!("<!-- {marker}:begin -->"), format!("<!-- {marker}:end -->"));
    let old = std::fs::read_to_string(path).unwrap_or_default();
    let block = format!("{begin}\n{text}{end}");
    let new = match (old.find(&begin), old.find(&end)) {
        (Some(b), Some(e)) if e > b => format!("{}{block}{}", &old[..b], &old[e + end.len()..]),
        _ => format!("{old}{}{block}\n", if old.is_empty() || old.ends_with('\n') { "" } else { "\n" }),
    };
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).context("the Markdown path has no file name")?;
    write_atomic(dir, name, new.as_bytes())
}
