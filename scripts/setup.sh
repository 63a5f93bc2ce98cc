#!/usr/bin/env bash
# Create .venv and install vihe with its extras. Idempotent: a second run only checks.
#   VIHE_PYTHON       interpreter to build the venv from (default: python3.11, else python3)
#   VIHE_TORCH        pip requirement for PyTorch (default: torch==2.13.0, the CPU wheel);
#                     CUDA users: VIHE_TORCH="torch==2.5.1" VIHE_TORCH_INDEX=https://... bash scripts/setup.sh
#   VIHE_TORCH_INDEX  optional --index-url for the torch wheel
#   VIHE_EXTRAS       extras to install (default: dev,sim; dev with VIHE_SIM=0)
#   VIHE_SIM=0        skip the simulation extra (ManiSkill3 and its dependencies, about 800 MB) and the software Vulkan
#                     driver that machines without a Vulkan device get (scripts/fetch_vulkan.sh)
set -euo pipefail
cd "$(dirname "$0")/.."
# pip's own output (index warnings, resolver notes) goes to a log: setup prints its own progress
# lines, and the log's tail only when a step fails.
log=$(mktemp)
trap 'rm -f "$log"' EXIT
quietly() { "$@" >>"$log" 2>&1 || { echo "[setup] failed: $*" >&2; tail -n 40 "$log" >&2; exit 1; }; }
PY=${VIHE_PYTHON:-$(command -v python3.11 || command -v python3)}
TORCH=${VIHE_TORCH:-torch==2.13.0}
if [ "${VIHE_SIM:-1}" = "0" ]; then EXTRAS=${VIHE_EXTRAS:-dev}; else EXTRAS=${VIHE_EXTRAS:-dev,sim}; fi
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
VPY=.venv/bin/python
"$VPY" -m pip install -q --upgrade pip >>"$log" 2>&1 || true  # an old pip still works
if ! "$VPY" -c "import torch" >/dev/null 2>&1; then
  echo "[setup] installing $TORCH"
  if [ -n "${VIHE_TORCH_INDEX:-}" ]; then
    quietly "$VPY" -m pip install -q "$TORCH" --index-url "$VIHE_TORCH_INDEX"
  else
    quietly "$VPY" -m pip install -q "$TORCH"
  fi
fi
stamp=.venv/.vihe-installed
want="$(cat pyproject.toml | sha1sum | cut -c1-16) $EXTRAS"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing vihe[$EXTRAS]"
  quietly "$VPY" -m pip install -q -e ".[$EXTRAS]"
  echo "$want" > "$stamp"
fi
case ",$EXTRAS," in *,sim,*) bash scripts/fetch_vulkan.sh ;; esac
"$VPY" -c "import torch, vihe; print(f'[setup] vihe {vihe.__version__}, torch {torch.__version__}, cuda={torch.cuda.is_available()}')"
