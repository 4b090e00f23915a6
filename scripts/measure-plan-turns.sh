#!/usr/bin/env bash
# What test-time rotation (`floorloc serve --plan-turns N`) costs: for N = 1,
# 2, 4 in turn (ROUNDS times, alternating, so the host's slow and fast
# periods fall on every setting), a release server on a private port and
# data dir, PutFloorplan of examples/demo/floorplan.png, 200-frame streams
# SINGLE and SEQUENCE at concurrency 1, 8 s of unary at concurrency 4, and
# the server's RSS. One line per run; the JSON of each case in $OUT_DIR.
#   scripts/measure-plan-turns.sh [OUT_DIR] [BUNDLE]
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-/tmp/floorloc-plan-turns}"
bundle="${2:-models/sloft-tiny}"
port="${PORT:-50091}"
rounds="${ROUNDS:-2}"
mkdir -p "$out"
cargo build --release --quiet -p floorloc -p floorloc-loadtest --bins
plan=examples/demo/floorplan.png
ppm=$(.venv/bin/python -c "import json;print(json.load(open('examples/demo/floorplan.json'))['pixels_per_meter'])")
lt() { target/release/floorloc-loadtest --target "http://127.0.0.1:$port" --quiet --json "$@"; }
for round in $(seq 1 "$rounds"); do
  for n in 1 2 4; do
    data=$(mktemp -d)
    target/release/floorloc serve --plan-turns "$n" --listen "127.0.0.1:$port" \
      --metrics-listen "127.0.0.1:$((port + 1))" --data-dir "$data" --model "$bundle" >"$out/server_$n.log" 2>&1 &
    server=$!
    for _ in $(seq 1 300); do
      if lt --requests 1 --put-floorplan "$plan" --ppm "$ppm" >"$out/put_${n}_$round.json" 2>/dev/null; then break; fi
      kill -0 $server 2>/dev/null || { cat "$out/server_$n.log"; exit 1; }
      sleep 0.2
    done
    lt --mode stream --concurrency 1 --requests 200 --warmup 20 >"$out/stream_${n}_$round.json"
    lt --mode sequence --concurrency 1 --requests 200 --warmup 20 >"$out/sequence_${n}_$round.json"
    lt --mode unary --concurrency 4 --duration 8s --warmup 20 >"$out/c4_${n}_$round.json"
    rss=$(awk '/VmRSS/ {print $2}' "/proc/$server/status")
    kill $server
    wait $server 2>/dev/null || true
    rm -rf "$data"
    .venv/bin/python - "$out" "$n" "$round" "$rss" <<'PY'
import json, sys
out, n, r, rss = sys.argv[1:]
load = lambda case: json.load(open(f"{out}/{case}_{n}_{r}.json"))
put, st, sq, c4 = load("put")["floorplan_put_ms"], load("stream"), load("sequence"), load("c4")
t = lambda d: d["server_timings"]["mean_ms"]
print(f"plan turns {n}, round {r}: PutFloorplan {put['total']:.1f} ms (encode {put['floorplan_encode']:.1f}); "
      f"stream p50 {st['latency_ms']['p50']:.2f} p99 {st['latency_ms']['p99']:.2f} ms (fuse {t(st)['fuse']:.2f}, "
      f"post {t(st)['postprocess']:.2f}); sequence p50 {sq['latency_ms']['p50']:.2f} (fuse {t(sq)['fuse']:.2f}); "
      f"concurrency 4: {c4['ok_rate']:.1f} frames/s; RSS {rss} KiB")
PY
  done
done
