#!/usr/bin/env bash
# tract (floorloc's engine) against onnxruntime, stage by stage, on one
# bundle: builds the tract side, then alternates rounds of the two.
#   scripts/bench-engine.sh [BUNDLE] [bench_engine.py flags...]
# e.g. scripts/bench-engine.sh models/sloft-tiny --rounds 5 --json /tmp/tiny.json
set -euo pipefail
cd "$(dirname "$0")/.."
bundle="${1:-models/sloft-tiny}"
shift || true
cargo build --release --quiet --example engine_bench
exec .venv/bin/python scripts/bench_engine.py "$bundle" "$@"
