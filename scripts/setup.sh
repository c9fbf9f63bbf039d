#!/usr/bin/env bash
# Creates .venv at the project root and installs the project (add --dev for test extras).
# PyTorch first, pinned to the local CPU build: an unpinned torch pulls a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  .venv/bin/pip install -q torch==2.13.0
fi
if [ "${1:-}" = "--dev" ]; then
  .venv/bin/pip install -q -e ".[dev]"
  # the browser test: Debian's chromium and tesseract (what a person sees in the Rerun web
  # viewer is read off its pixels), playwright-core from npm to drive chromium
  missing=""
  command -v chromium >/dev/null 2>&1 || missing="$missing chromium"
  command -v tesseract >/dev/null 2>&1 || missing="$missing tesseract-ocr"
  if [ -n "$missing" ]; then
    if [ "$(id -u)" = 0 ]; then
      (apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $missing) >/dev/null \
        || echo "warning: could not install$missing (the browser test will fail in CI)" >&2
    else
      echo "warning: install$missing (sudo apt-get install$missing) for the browser test" >&2
    fi
  fi
  if command -v npm >/dev/null 2>&1; then
    (cd tests/browser && npm ci --no-audit --no-fund --silent) || echo "warning: npm ci failed in tests/browser" >&2
  fi
else
  .venv/bin/pip install -q -e .
fi
.venv/bin/rerun analytics disable >/dev/null 2>&1 || true
