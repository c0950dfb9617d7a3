#!/usr/bin/env bash
# The transport benchmark behind docs/bench.md: an in-process server (local:) and a server in a
# separate process, each beside in-process stepping and a raw TCP ping-pong, in one run.
# Usage: scripts/bench.sh [ENV_ID] [STEPS]
#        scripts/bench.sh pool             the worker pool: 1 vs 2 worker processes, 64 simulated workers
#        scripts/bench.sh gcl [REPEATS]   the policy step (gcl) beside the original GPS code and NumPy,
#                                          alternated (ROUNDS=5), one thread each; GPS_DIR = a cbfinn/gps checkout
#        scripts/bench.sh gcl-ioc          one IOC step (burn) beside NumPy, and GCL's time per iteration
set -euo pipefail
cd "$(dirname "$0")/.."
# A Python with the given modules: the test venv if it has them, else a venv under /tmp.
numpy_python() {
  local mods=${1:-numpy} py=.venv/bin/python
  local check="import ${mods// /, }"
  if ! { [ -x "$py" ] && "$py" -c "$check" 2>/dev/null; }; then
    py=/tmp/gcl-bench-venv/bin/python
    if ! { [ -x "$py" ] && "$py" -c "$check" 2>/dev/null; }; then
      [ -x "$py" ] || python3 -m venv /tmp/gcl-bench-venv >&2
      # shellcheck disable=SC2086
      "$py" -m pip install --quiet --disable-pip-version-check $mods >&2
    fi
  fi
  echo "$py"
}
if [ "${1:-}" = gcl-ioc ]; then
  export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 BLIS_NUM_THREADS=1
  py=$(numpy_python)
  dir=$(mktemp -d)
  trap 'rm -rf "$dir"' EXIT
  cargo run --quiet --release -p gcl --bin gcl --locked -- bench-train --write-inputs "$dir"
  for size in nav2d peg; do
    echo "## IOC step, $size network: NumPy on the same inputs"
    "$py" scripts/bench_ioc_numpy.py "$dir/$size"
  done
  exit
fi
if [ "${1:-}" = pool ]; then
  [ -x .venv/bin/gymwire-serve ] || { echo "run ./scripts/test.sh once first: it creates .venv" >&2; exit 1; }
  cargo build --release --locked --bin gymwire >&2
  exec target/release/gymwire bench-pool --rollouts 150
fi
if [ "${1:-}" = gcl ]; then
  # Rust `gcl bench`, the original GPS code (cbfinn/gps) and our NumPy script on the same inputs,
  # alternated over ROUNDS rounds, one thread each, outputs checked against each other.
  repeats=${2:-10}
  rounds=${ROUNDS:-5}
  export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 BLIS_NUM_THREADS=1
  py=$(numpy_python "numpy scipy")
  # GPS is not vendored: GPS_DIR points at a checkout, else it is cloned once into target/ at
  # the commit the published figures used.
  gps=${GPS_DIR:-target/gps-original}
  if [ ! -d "$gps/python/gps" ]; then
    git clone --quiet https://github.com/cbfinn/gps "$gps" >&2 &&
      git -C "$gps" checkout --quiet 82fa6cc || {
      echo "the GPS source is needed: set GPS_DIR to a cbfinn/gps checkout (commit 82fa6cc)" >&2
      exit 1
    }
  fi
  cargo build --quiet --release -p gcl --bin gcl --locked >&2
  out=${OUT:-target/bench-gcl}
  GPS_DIR=$gps GCL=target/release/gcl "$py" scripts/gps_original/rounds.py --rounds "$rounds" --repeats "$repeats" --out "$out"
  echo "(inputs, per-run logs and summary.md are in $out)" >&2
  exit
fi
env_id=${1:-PointMass-v0}
steps=${2:-10000}
cargo build --release --locked --bin gymwire >&2
bin=target/release/gymwire
echo "## server in-process (local:$env_id)"
"$bin" bench "local:$env_id" --steps "$steps" --rollouts 1000
echo
echo "## server in a separate process (gymwire serve $env_id)"
log=$(mktemp)
"$bin" serve "$env_id" --listen 127.0.0.1:0 >"$log" &
pid=$!
trap 'kill $pid 2>/dev/null || true; rm -f "$log"' EXIT
for _ in $(seq 100); do grep -q grpc:// "$log" && break; sleep 0.05; done
addr=$(grep -o 'grpc://[0-9.:]*' "$log")
"$bin" bench "$addr" --steps "$steps" --rollouts 1000
