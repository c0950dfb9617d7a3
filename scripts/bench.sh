#!/usr/bin/env bash
# The transport benchmark behind docs/bench.md: an in-process server (local:) and a server in a
# separate process, each beside in-process stepping and a raw TCP ping-pong, in one run.
# Usage: scripts/bench.sh [ENV_ID] [STEPS]
#        scripts/bench.sh pool             the worker pool: 1 vs 2 worker processes, 64 simulated workers
#        scripts/bench.sh gcl [REPEATS]   the policy step (gcl) side by side with NumPy, one thread each
#        scripts/bench.sh gcl-ioc          one IOC step (burn) beside NumPy, and GCL's time per iteration
set -euo pipefail
cd "$(dirname "$0")/.."
numpy_python() {
  local py=.venv/bin/python
  if ! { [ -x "$py" ] && "$py" -c 'import numpy' 2>/dev/null; }; then
    py=/tmp/gcl-bench-venv/bin/python
    if ! { [ -x "$py" ] && "$py" -c 'import numpy' 2>/dev/null; }; then
      python3 -m venv /tmp/gcl-bench-venv >&2
      "$py" -m pip install --quiet --disable-pip-version-check numpy >&2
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
  repeats=${2:-20}
  # One thread on both sides: matrixmultiply runs unthreaded; BLAS/OpenMP pinned here and in the script.
  export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 BLIS_NUM_THREADS=1
  py=$(numpy_python)
  dir=$(mktemp -d)
  trap 'rm -rf "$dir"' EXIT
  cargo run --quiet -p gcl --bin gcl --locked -- bench --repeats "$repeats" --write-inputs "$dir" >&2
  "$py" scripts/bench_gcl_numpy.py --inputs "$dir" --repeats "$repeats"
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
