#!/usr/bin/env bash
# The transport benchmark behind docs/bench.md: an in-process server (local:) and a server in a
# separate process, each beside in-process stepping and a raw TCP ping-pong, in one run.
# Usage: scripts/bench.sh [ENV_ID] [STEPS]
set -euo pipefail
cd "$(dirname "$0")/.."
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
