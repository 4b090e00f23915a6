#!/usr/bin/env bash
# The whole test suite: the trainer's pytest suite and the Rust tests.
# Creates .venv (PyTorch, onnxruntime, ...) on first use.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-python.sh
echo "== trainer (pytest)"
(cd trainer && ../.venv/bin/python -m pytest -q --durations=8)
echo "== service (cargo fmt --check, cargo test)"
if cargo fmt --version >/dev/null 2>&1; then
  cargo fmt --check
else
  echo "rustfmt is not installed (rustup component add rustfmt): formatting not checked"
fi
cargo test --workspace --locked
