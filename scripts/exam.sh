#!/usr/bin/env bash
# Install (if needed) and run a complete simulated exam. Extra arguments go to `auscultate exam`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/auscultate exam "$@"
