#!/usr/bin/env bash
# Install Debian's Chromium for the viewer's browser test (tests/viewer): Playwright drives it,
# so no browser is downloaded at test time. scripts/test.sh calls this in CI (CI=1) when no
# Chromium is on PATH; elsewhere the browser tests skip with a message naming what is missing.
set -euo pipefail
if command -v chromium >/dev/null 2>&1; then exit 0; fi
SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
echo "[setup] installing chromium (Debian package)"
$SUDO apt-get update -qq >/dev/null
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends chromium >/dev/null
chromium --version
