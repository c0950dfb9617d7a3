#!/usr/bin/env bash
# Every test of the project, from a fresh clone. Called by .ci/run and by the README.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace --locked
