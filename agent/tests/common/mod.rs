//! Helpers of the `gcl` binary's integration tests.

#![allow(dead_code)]

use std::path::PathBuf;
use std::process::Output;

/// A fresh temporary folder named after the test file's `prefix` and `name`.
pub(crate) fn tmp(prefix: &str, name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gymwire-{prefix}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The command's stdout, after checking that it succeeded (with both streams in the message).
pub(crate) fn ok(out: &Output) -> String {
    let (o, e) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "gcl failed\nstdout:\n{o}\nstderr:\n{e}");
    o.to_string()
}

/// The `--json` summary: the last line of stdout.
pub(crate) fn last_json(stdout: &str) -> serde_json::Value {
    serde_json::from_str(stdout.lines().last().unwrap()).unwrap()
}
