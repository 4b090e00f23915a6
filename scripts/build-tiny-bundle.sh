#!/usr/bin/env bash
# Reproduces models/sloft-tiny/ from nothing: generate the synthetic world,
# train (seed 0), evaluate on the test floors, export with fixtures.
# About 75 minutes on 2 cores of a CPU with AMX (the development host), where
# PRECISION=auto trains in bf16 (the plan's room pre-training and the
# training ~67 of the minutes); deterministic up to floating-point noise.
# On a CPU without bf16 hardware auto means float32, and a step costs more:
# 0.86 s against 0.27 s on a 2-core Skylake-SP host (about 2.5 hours).
# FLOORS / WALKS size the training pool (the shipped bundle: 800 x 4).
# Then the sequence aggregator is trained again, alone, against the frozen
# stages (retrain_aggregator: AGG_STEPS on an AGG_FLOORS x AGG_WALKS pool);
# see trainer/README.md, "The pooled aggregator". Last, the whole model
# trains on from that bundle's weights on the same larger pool, twice
# (MORE_STEPS, then MORE_STEPS2 at half the learning rate; 46.6 and 32.7
# minutes in float32 on the Skylake-SP host). Then the fusion stage alone is
# trained again with a 16-channel position head against that bundle's frozen
# encoders (retrain_fusion --config tiny-pooled-h16, H16_STEPS; 34.1 minutes
# there), exported as 0.9.1, and its yaw read off its yaw bins (retrain_fusion
# --config tiny-yaw-readout --train fresh, READOUT_STEPS; 2.3-4.0 minutes) as
# 0.10.0, whose sequence aggregator is last trained again without its MLP
# (retrain_aggregator --mlp-ratio 0, NOMLP_STEPS) as the shipped 0.12.0 (0.11.0
# and 0.11.1 were the same weights in earlier exported forms);
# Each evaluation runs on the 600 test floors (evaluate.TEST_FLOORS: about
# 4 minutes, 83 s more the first time to build their pool).
# trainer/README.md, "More floors", "A lighter position head", "Reading the
# yaw off its bins" and "An aggregator without its MLP".
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-python.sh
cd trainer
PY=../.venv/bin/python
STEPS="${STEPS:-10000}"
PLAN_PRETRAIN="${PLAN_PRETRAIN:-6000}"
PRECISION="${PRECISION:-auto}"
THREADS="${THREADS:-2}"
FLOORS="${FLOORS:-800}"
WALKS="${WALKS:-4}"
RUN="${RUN:-runs/tiny}"
MORE_RUN="${MORE_RUN:-runs/tiny-more}"
MORE_STEPS="${MORE_STEPS:-2600}"
MORE_RUN2="${MORE_RUN2:-runs/tiny-more2}"
MORE_STEPS2="${MORE_STEPS2:-2200}"
H16_RUN="${H16_RUN:-runs/h16}"
H16_STEPS="${H16_STEPS:-3000}"
READOUT_RUN="${READOUT_RUN:-runs/yawread2}"
READOUT_STEPS="${READOUT_STEPS:-600}"
AGG_STEPS="${AGG_STEPS:-2000}"
AGG_FLOORS="${AGG_FLOORS:-3200}"
AGG_WALKS="${AGG_WALKS:-2}"
$PY -m floorloc_trainer.train --config tiny --out "$RUN" --steps "$STEPS" --warmup 100 --val-every 200 --ckpt-every 100 --seed 0 --threads "$THREADS" \
  --floors "$FLOORS" --walks "$WALKS" --plan-pretrain "$PLAN_PRETRAIN" --precision "$PRECISION"
$PY -m floorloc_trainer.evaluate --config tiny --checkpoint "$RUN/last.pt" --out "$RUN/eval.json"
rm -rf ../models/sloft-tiny
$PY -m floorloc_trainer.export --config tiny --checkpoint "$RUN/last.pt" --evaluation "$RUN/eval.json" \
  --fixtures --keep-weights --version 0.5.0 --out ../models/sloft-tiny
# 0.6.0's sequence aggregator (the pooled one) trained against the stages just
# exported, which stay frozen; re-evaluates both modes and rewrites the bundle
$PY -m floorloc_trainer.retrain_aggregator --bundle ../models/sloft-tiny --out ../models/sloft-tiny \
  --version 0.6.0 --steps "$AGG_STEPS" --floors "$AGG_FLOORS" --walks "$AGG_WALKS" --seed 0 --threads "$THREADS"
# Trains the shipped bundle's model on, from its weights, on the larger pool,
# and exports the result in its place: more_floors RUN STEPS LR SEED VERSION
more_floors() {
  $PY -m floorloc_trainer.train --config tiny-pooled --init-bundle ../models/sloft-tiny --out "$1" \
    --floors "$AGG_FLOORS" --walks "$AGG_WALKS" --steps "$2" --warmup 100 --lr "$3" --val-every 250 --ckpt-every 100 \
    --seed "$4" --threads "$THREADS" --precision "$PRECISION"
  $PY -m floorloc_trainer.evaluate --config tiny-pooled --checkpoint "$1/last.pt" --out "$1/eval.json"
  rm -rf ../models/sloft-tiny
  $PY -m floorloc_trainer.export --config tiny-pooled --checkpoint "$1/last.pt" --evaluation "$1/eval.json" \
    --fixtures --keep-weights --version "$5" --out ../models/sloft-tiny
}
# 0.7.0: every stage trained on from 0.6.0's weights, on four times the floors;
# 0.8.0: a second round from 0.7.0's weights at half the learning rate
more_floors "$MORE_RUN" "$MORE_STEPS" 1e-3 0 0.7.0
more_floors "$MORE_RUN2" "$MORE_STEPS2" 5e-4 1 0.8.0
# 0.9.x: 0.8.0's encoders and aggregator with a fusion stage of a lighter head
# (0.9.1 is 0.9.0 in the exported form of the current model code)
$PY -m floorloc_trainer.retrain_fusion --bundle ../models/sloft-tiny --config tiny-pooled-h16 --out "$H16_RUN" \
  --steps "$H16_STEPS" --lr 1e-3 --val-every 500 --floors "$AGG_FLOORS" --walks "$AGG_WALKS" --seed 0 --threads "$THREADS"
$PY -m floorloc_trainer.evaluate --config tiny-pooled-h16 --checkpoint "$H16_RUN/last.pt" --out "$H16_RUN/eval.json"
rm -rf ../models/sloft-tiny
$PY -m floorloc_trainer.export --config tiny-pooled-h16 --checkpoint "$H16_RUN/last.pt" --evaluation "$H16_RUN/eval.json" \
  --fixtures --keep-weights --version 0.9.1 --out ../models/sloft-tiny
# 0.10.0: 0.9.1 with its yaw read off its yaw bins (tiny-yaw-readout: no per-cell direction
# refinement, the cells weighted towards the peak's), only the two parameters of its new
# concentration map trained (READOUT_STEPS; 2.3-4.0 minutes here); the position path is 0.9.1's
$PY -m floorloc_trainer.retrain_fusion --bundle ../models/sloft-tiny --config tiny-yaw-readout --train fresh \
  --out "$READOUT_RUN" --steps "$READOUT_STEPS" --lr 1e-2 --val-every 200 --floors "$AGG_FLOORS" --walks "$AGG_WALKS" \
  --seed 0 --threads "$THREADS"
$PY -m floorloc_trainer.evaluate --config tiny-yaw-readout --checkpoint "$READOUT_RUN/last.pt" --out "$READOUT_RUN/eval.json"
rm -rf ../models/sloft-tiny
$PY -m floorloc_trainer.export --config tiny-yaw-readout --checkpoint "$READOUT_RUN/last.pt" \
  --evaluation "$READOUT_RUN/eval.json" --fixtures --keep-weights --version "${VERSION:-0.10.0}" --out ../models/sloft-tiny
# 0.11.0: 0.10.0 with a sequence aggregator without its MLP (tiny-light-aggregator: half the
# stage's cost in tract), started from 0.10.0's aggregator and trained on against the frozen
# stages on the third round's pool of NOMLP_FLOORS x NOMLP_WALKS (1,200 steps: 6.2 minutes on
# the AMD EPYC host, after 13.8 minutes encoding the pool; trainer/README.md, "An aggregator
# without its MLP")
$PY -m floorloc_trainer.retrain_aggregator --bundle ../models/sloft-tiny --out ../models/sloft-tiny \
  --version "${AGG_VERSION:-0.12.0}" --mlp-ratio 0 --init-from-bundle --floors "${NOMLP_FLOORS:-6400}" \
  --walks "${NOMLP_WALKS:-1}" --steps "${NOMLP_STEPS:-1200}" --warmup 50 --lr 5e-4 --seed 0 --threads "$THREADS" --val-every 300
$PY -m floorloc_trainer.demo --fixtures ../models/sloft-tiny/fixtures --out ../examples/demo
