#!/usr/bin/env bash
# One short GPU check for a lent device machine (no network there, PyTorch preinstalled):
# CUDA correctness tests of the renderer (including the no-host-sync check), then the render
# benchmark on CPU and CUDA. Usage on the device: bash benchmarks/device_check.sh
# Writes to $OUT (or ./device-out) : tests.txt, render.json, render.txt.
set -u
cd "$(dirname "$0")/.."
out=${OUT:-device-out}
mkdir -p "$out"
export PYTHONPATH=$PWD/src:$PWD
python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(), torch.cuda.get_device_name(0) if torch.cuda.is_available() else '')" | tee "$out/tests.txt"
python3 -m pytest -q -p no:cacheprovider tests/rendering tests/geometry 2>&1 | tail -15 | tee -a "$out/tests.txt"
python3 benchmarks/render.py --threads 16 --repeats 20 --json "$out/render.json" 2>&1 | tail -32 | tee "$out/render.txt"
