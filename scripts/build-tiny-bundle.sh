#!/usr/bin/env bash
# Reproduces models/sloft-tiny/ from nothing: generate the synthetic world,
# train (seed 0), evaluate on the test floors, export with fixtures.
# About 75 minutes on 2 CPU cores (the plan's room pre-training and the
# training ~65 of them); deterministic up to floating-point noise.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-python.sh
cd trainer
PY=../.venv/bin/python
STEPS="${STEPS:-10000}"
PLAN_PRETRAIN="${PLAN_PRETRAIN:-6000}"
PRECISION="${PRECISION:-bf16}"
THREADS="${THREADS:-2}"
RUN="${RUN:-runs/tiny}"
$PY -m floorloc_trainer.train --config tiny --out "$RUN" --steps "$STEPS" --warmup 100 --val-every 200 --ckpt-every 100 --seed 0 --threads "$THREADS" \
  --plan-pretrain "$PLAN_PRETRAIN" --precision "$PRECISION"
$PY -m floorloc_trainer.evaluate --config tiny --checkpoint "$RUN/last.pt" --out "$RUN/eval.json"
rm -rf ../models/sloft-tiny
$PY -m floorloc_trainer.export --config tiny --checkpoint "$RUN/last.pt" --evaluation "$RUN/eval.json" \
  --fixtures --version "${VERSION:-0.5.0}" --out ../models/sloft-tiny
$PY -m floorloc_trainer.demo --fixtures ../models/sloft-tiny/fixtures --out ../examples/demo
