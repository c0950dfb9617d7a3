#!/usr/bin/env bash
# Every test of the project, from a fresh clone: the formatting gate; creates .venv (Python >=
# 3.10), installs the Python package with its pinned test dependencies from PyPI; ruff; pytest;
# clippy with warnings as errors; the Rust tests (which include the cross-language ones driving
# the Python server); and the NumPy references of the policy step checked against the Rust
# results on identical inputs. Called by .ci/run.
set -euo pipefail
cd "$(dirname "$0")/.."
# Seconds, before the long builds.
cargo fmt --all --check
python=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$python" -m venv .venv
fi
# The package's Rust extension (gymwire._core) builds here with cargo: on a fresh clone this
# compiles the workspace's dependencies, several minutes, which the Rust tests then reuse.
echo "test.sh: installing the Python package and building its Rust extension (first build: minutes)" >&2
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e "envs/python[test]"
# The Python lint gate: the package, its tests and benchmarks, and scripts/ (rules in
# envs/python/pyproject.toml).
(cd envs/python && ../../.venv/bin/ruff check --quiet .)
.venv/bin/ruff check --quiet --config envs/python/pyproject.toml scripts
# MuJoCo renders headless through EGL.
export MUJOCO_GL=${MUJOCO_GL:-egl}
# pytest drives the Rust server too (DeepMind's dm_env_rpc compliance suite against it).
cargo build --locked --bin gymwire
export GYMWIRE_BIN="$PWD/target/debug/gymwire"
(cd envs/python && ../../.venv/bin/python -m pytest -q)
cargo clippy --workspace --all-targets --locked --quiet -- -D warnings
cargo test --workspace --locked
# scripts/bench_gcl_numpy.py's NumPy routines (GPS's algorithms) against the Rust results on the
# inputs gcl writes, one repeat: the side-by-side reference cannot drift from the code it checks.
refs=$(mktemp -d)
trap 'rm -rf "$refs"' EXIT
cargo run --quiet --locked -p gcl --bin gcl -- bench --repeats 1 --write-inputs "$refs" >/dev/null
.venv/bin/python scripts/bench_gcl_numpy.py --inputs "$refs" --repeats 1 | sed -n '/^Same results/,$p'
