#!/usr/bin/env bash
# Issue 4's service targets, end to end over gRPC on loopback: starts a
# release server on a private port and data dir, registers
# examples/demo/floorplan.png, then runs floorloc-loadtest:
#   unary / stream SINGLE / stream SEQUENCE at concurrency 1 (p50 per frame,
#   sequence vs single cost, also in five alternating pairs of short runs),
#   unary at concurrency 4 (frames/s), and an open loop at 10x the
#   concurrency-4 rate (refusal latency, p99 of what is taken, RSS before
#   and after).
# Server flags come from the environment (FLOORLOC_WORKERS, FLOORLOC_MAX_BATCH,
# FLOORLOC_QUEUE_CAPACITY, FLOORLOC_INFERENCE_CPUS, ...). LOADGEN_CPUS keeps
# the load generator to those CPUs (taskset -c): on a small host that is as
# near as loopback comes to a client on another machine, e.g. LOADGEN_CPUS=0
# FLOORLOC_INFERENCE_CPUS=1 on 2 cores (the server's network threads share
# CPU 0 with the load generator, the model has CPU 1).
# LOADTEST_ARGS goes to every load-test run, e.g. "--raw --frame-side 128"
# (frames as raw RGB pixels at the model's size, what a client that holds
# camera buffers sends).
# Results: one JSON per case in $OUT_DIR.
#   scripts/measure-service.sh [OUT_DIR] [BUNDLE]
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-/tmp/floorloc-measure}"
bundle="${2:-models/sloft-tiny}"
port="${PORT:-50071}"
n="${REQUESTS:-300}"
mkdir -p "$out"
cargo build --release --quiet -p floorloc -p floorloc-loadtest --bins
data="$(mktemp -d)"
target/release/floorloc serve --listen "127.0.0.1:$port" --metrics-listen "127.0.0.1:$((port + 1))" \
  --data-dir "$data" --model "$bundle" >"$out/server.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null; wait $server 2>/dev/null; rm -rf "$data"' EXIT
pin=()
if [ -n "${LOADGEN_CPUS:-}" ]; then pin=(taskset -c "$LOADGEN_CPUS"); fi
read -r -a extra <<<"${LOADTEST_ARGS:-}"
lt() { "${pin[@]}" target/release/floorloc-loadtest --target "http://127.0.0.1:$port" --quiet --json "${extra[@]}" "$@"; }
rss() { awk '/VmRSS/ {print $2}' "/proc/$server/status"; }
# The port answers once the model is loaded; PutFloorplan then encodes the plan.
plan=examples/demo/floorplan.png
ppm=$(.venv/bin/python -c "import json;print(json.load(open('examples/demo/floorplan.json'))['pixels_per_meter'])")
for _ in $(seq 1 600); do
  if lt --requests 1 --put-floorplan "$plan" --ppm "$ppm" >"$out/put.json" 2>/dev/null; then break; fi
  kill -0 $server 2>/dev/null || { cat "$out/server.log"; exit 1; }
  sleep 0.2
done
echo "server up (pid $server, RSS $(rss) KiB)"
lt --mode unary --concurrency 1 --requests "$n" --warmup 20 >"$out/unary_c1.json"
lt --mode stream --concurrency 1 --requests "$n" --warmup 20 >"$out/stream_c1.json"
lt --mode sequence --concurrency 1 --requests "$n" --warmup 20 >"$out/sequence_c1.json"
# the same two modes in alternating short runs, so that the host's slow and
# fast periods fall on both: the SEQUENCE / SINGLE ratio per pair (the order
# flips every pair, so a steady drift does not favour one mode)
for i in 1 2 3 4 5; do
  modes="stream sequence"
  if [ $((i % 2)) -eq 0 ]; then modes="sequence stream"; fi
  for m in $modes; do
    lt --mode "$m" --concurrency 1 --requests 60 --warmup 10 >"$out/pair_${m}_$i.json"
  done
done
lt --mode unary --concurrency 4 --duration 15s --warmup 20 >"$out/unary_c4.json"
sustainable=$(.venv/bin/python -c "import json;print(json.load(open('$out/unary_c4.json'))['ok_rate'])")
rate=$(.venv/bin/python -c "print(round(10 * $sustainable, 1))")
rss_before=$(rss)
lt --mode unary --rate "$rate" --duration 15s --max-in-flight 2000 --connections 4 --concurrency 4 >"$out/overload.json"
rss_after=$(rss)
sleep 2
rss_settled=$(rss)
lt --mode unary --concurrency 1 --requests "$n" >"$out/unary_c1_after.json"
printf '{"rss_kib": {"before_overload": %s, "after_overload": %s, "two_s_later": %s}, "overload_rate": %s}\n' \
  "$rss_before" "$rss_after" "$rss_settled" "$rate" >"$out/rss.json"
.venv/bin/python scripts/summarize_measure.py "$out"
