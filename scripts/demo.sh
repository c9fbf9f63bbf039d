#!/usr/bin/env bash
# The README's main command: install into .venv and fly the demo.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/uav demo "$@"
