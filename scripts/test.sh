#!/usr/bin/env bash
# The test command: set up the environment (idempotent), lint and format-check, then run the
# whole test suite (in CI, with Chromium installed for the viewer's browser test).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if [ -n "${CI:-}" ]; then bash scripts/install_chromium.sh; fi  # the viewer's browser test
.venv/bin/ruff check .
.venv/bin/ruff format --check .
exec .venv/bin/python -m pytest -q "$@"
