#!/usr/bin/env bash
# Every test of the project, from a fresh clone: creates .venv (Python >= 3.10), installs the
# Python package with its pinned test dependencies from PyPI, runs pytest, then the Rust tests
# (which include the cross-language ones driving the Python server). Called by .ci/run.
set -euo pipefail
cd "$(dirname "$0")/.."
python=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$python" -m venv .venv
fi
# The package's Rust extension (gymwire._core) builds here with cargo: on a fresh clone this
# compiles the workspace's dependencies, several minutes, which the Rust tests then reuse.
echo "test.sh: installing the Python package and building its Rust extension (first build: minutes)" >&2
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e "envs/python[test]"
# MuJoCo renders headless through EGL.
export MUJOCO_GL=${MUJOCO_GL:-egl}
# pytest drives the Rust server too (DeepMind's dm_env_rpc compliance suite against it).
cargo build --locked --bin gymwire
export GYMWIRE_BIN="$PWD/target/debug/gymwire"
(cd envs/python && ../../.venv/bin/python -m pytest -q)
cargo test --workspace --locked
