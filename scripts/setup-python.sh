#!/usr/bin/env bash
# Creates .venv with the trainer's Python dependencies (idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
if ! .venv/bin/python -c "import torch, onnx, onnxruntime, onnxscript, numpy, PIL, pytest, tqdm" 2>/dev/null; then
  .venv/bin/pip install --quiet --disable-pip-version-check -r trainer/requirements.txt
fi
