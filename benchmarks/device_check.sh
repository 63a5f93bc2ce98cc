#!/usr/bin/env bash
# One short GPU check for a lent device machine (no network there, PyTorch preinstalled):
# CUDA correctness tests (renderer incl. the no-host-sync check, policy CPU-vs-CUDA), then the
# render, inference and training-throughput benchmarks on CPU and CUDA.
# Usage on the device: bash benchmarks/device_check.sh   Writes to $OUT (or ./device-out).
set -u
cd "$(dirname "$0")/.."
out=${OUT:-device-out}
mkdir -p "$out"
export PYTHONPATH=$PWD/src:$PWD
python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(), torch.cuda.get_device_name(0) if torch.cuda.is_available() else '')" | tee "$out/tests.txt"
python3 -m pytest -q -p no:cacheprovider tests/rendering tests/geometry tests/policies/test_policy.py::test_cuda_matches_cpu tests/policies/test_modeling.py tests/policies/test_heads.py 2>&1 | tail -15 | tee -a "$out/tests.txt"
python3 -m benchmarks.render --threads 16 --repeats 20 --json "$out/render.json" 2>&1 | tail -32 | tee "$out/render.txt"
python3 -m benchmarks.inference --devices cuda --repeats 10 --json "$out/inference.json" 2>&1 | tail -12 | tee "$out/inference.txt"
python3 -m benchmarks.train_throughput --devices cuda --steps 5 --json "$out/train_throughput.json" 2>&1 | tail -12 | tee "$out/train_throughput.txt"
