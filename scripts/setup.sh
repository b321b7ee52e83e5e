#!/usr/bin/env bash
# Set up everything this project needs on a fresh Debian/Ubuntu machine:
#   system library for open3d (libusb-1.0), a virtual environment in .venv, the package itself;
#   with --test also Debian's chromium (the report's browser test), PulseAudio and PortAudio (the audio
#   driver's tests), each only if missing, and, where npm is, the TypeScript MCAP reader.
# Usage: bash scripts/setup.sh            # runtime only
#        bash scripts/setup.sh --test     # runtime + test/lint/train extras
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS=""
[[ "${1:-}" == "--test" ]] && EXTRAS="[test]"

if ! ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so.0"; then
  echo "setup: installing libusb-1.0-0 (open3d needs it)" >&2
  SUDO=""; [[ "$(id -u)" != "0" ]] && SUDO="sudo"
  $SUDO apt-get update -qq >/dev/null && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi
# The report's browser test (tests/test_report.py) drives Debian's chromium through Playwright.
if [[ -n "$EXTRAS" ]] && [[ ! -x /usr/bin/chromium ]]; then
  echo "setup: installing chromium (the report's browser test needs it)" >&2
  SUDO=""; [[ "$(id -u)" != "0" ]] && SUDO="sudo"
  $SUDO apt-get update -qq >/dev/null && $SUDO apt-get install -y -qq chromium >/dev/null
fi
# The TypeScript MCAP reader (tests/test_mcap_ts_reader.py reads our logs with it), when Node.js is there.
if [[ -n "$EXTRAS" ]] && command -v npm >/dev/null && [[ ! -d tests/mcap_ts/node_modules/@mcap/core ]]; then
  echo "setup: installing the TypeScript MCAP reader into tests/mcap_ts (npm)" >&2
  npm install --prefix tests/mcap_ts --no-audit --no-fund --silent >/dev/null 2>&1 \
    || echo "setup: npm install failed; tests/test_mcap_ts_reader.py will skip" >&2
fi
if [[ -n "$EXTRAS" ]]; then  # the audio driver's tests record through a real sound server (tests/test_audio.py)
  MISSING=""
  command -v pulseaudio >/dev/null 2>&1 || MISSING="$MISSING pulseaudio"
  command -v paplay >/dev/null 2>&1 || MISSING="$MISSING pulseaudio-utils"
  ldconfig -p 2>/dev/null | grep -q "libportaudio.so.2" || MISSING="$MISSING libportaudio2"
  if [[ -n "$MISSING" ]]; then
    echo "setup: installing$MISSING (the audio driver's tests)" >&2
    SUDO=""; [[ "$(id -u)" != "0" ]] && SUDO="sudo"
    $SUDO apt-get update -qq >/dev/null && $SUDO apt-get install -y -qq --no-install-recommends $MISSING >/dev/null
  fi
fi
PY="${PYTHON:-python3}"
if [[ ! -x .venv/bin/python ]]; then
  echo "setup: creating .venv with $($PY --version)" >&2
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
echo "setup: installing auscultate${EXTRAS} into .venv (first time: a few minutes)" >&2
.venv/bin/python -m pip install -q -e ".${EXTRAS}" 2>&1 | grep -vE "^(WARNING: Location|  )" | grep -v "^$" >&2 || true
.venv/bin/python -c "import open3d, zenoh, rerun, mcap, transitions" || { echo "setup: import check failed" >&2; exit 1; }
# Rerun's CLI writes analytics settings on first run; keep it offline and quiet.
.venv/bin/rerun analytics disable >/dev/null 2>&1 || true
