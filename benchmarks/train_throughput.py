"""Training throughput: samples/s and peak memory of one optimisation step (render + forward +
backward + LAMB), per config, VIHE against the RVT baseline, on CPU and on CUDA when present.

    .venv/bin/python benchmarks/train_throughput.py [--configs cpu-small rvt-small paper rvt] [--steps 3] [--json OUT]

Peak memory: CUDA ``max_memory_allocated`` over a step; CPU: the most tensor bytes alive at once
during a step (``benchmarks/memory.py``).
"""

from __future__ import annotations

import argparse
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))
sys.path.insert(0, str(REPO))

from benchmarks.common import (
    add_common_arguments,
    markdown_table,
    median_ms,
    scene_batch,
    setup_devices,
    sync,
    write_json,
)
from benchmarks.memory import PeakTensorMemory
from vihe.policies.vihe.configuration import load_config
from vihe.policies.vihe.policy import VIHEPolicy
from vihe.training.optim import build_optimizer

CPU_BATCH = {"cpu-small": 4, "rvt-small": 4, "paper": 2, "rvt": 2}
CUDA_BATCH = {"cpu-small": 16, "rvt-small": 16, "paper": 8, "rvt": 8}


def one_step(policy, optimizer, batch, precision, device, generator):
    ctx = torch.autocast(device.type, dtype=torch.bfloat16) if precision == "bf16" else nullcontext()
    with ctx:
        loss, _ = policy(batch, generator=generator)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
    optimizer.step()
    return float(loss.detach())


def measure(name, precision, device, steps, batch_size):
    config = load_config(name)
    torch.manual_seed(0)
    policy = VIHEPolicy(config).to(device).train()
    optimizer = build_optimizer(policy.parameters(), config.training)
    batch, source = scene_batch(config, batch_size, device)
    g = torch.Generator().manual_seed(0)
    one_step(policy, optimizer, batch, precision, device, g)  # warm-up (allocations, LAMB state)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        mem = nullcontext()
    else:
        mem = PeakTensorMemory()
    times = []
    for i in range(steps):
        sync(device)
        t0 = time.perf_counter()
        with mem if i == 0 else nullcontext():
            one_step(policy, optimizer, batch, precision, device, g)
        sync(device)
        times.append(time.perf_counter() - t0)
    peak = (torch.cuda.max_memory_allocated(device) - base) if device.type == "cuda" else mem.peak_bytes
    ms = median_ms(times[1:] if len(times) > 1 and device.type == "cpu" else times)
    S = config.rig.image_size
    tokens = config.language.max_tokens + config.num_stages * 5 * (S // config.network.patch_size) ** 2
    return {
        "device": device.type, "config": name, "method": "RVT" if config.num_stages == 1 else "VIHE",
        "precision": precision, "batch": batch_size, "stages": config.num_stages, "image_px": S, "tokens": tokens,
        "params_M": round(sum(p.numel() for p in policy.parameters()) / 1e6, 2),
        "ms_per_step": round(ms, 1), "samples_per_s": round(batch_size / (ms / 1e3), 2),
        "peak_mib": round(peak / 2**20, 1), "data": source,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(parser, ["cpu-small", "rvt-small", "paper", "rvt"], "train_throughput")
    parser.add_argument("--steps", type=int, default=3)
    args = parser.parse_args()
    devices = setup_devices(args)
    rows = []
    for dev in devices:
        device = torch.device(dev)
        for name in args.configs:
            precisions = ["bf16", "fp32"] if name in ("cpu-small", "rvt-small") else ["bf16"]
            for precision in precisions:
                bs = (CUDA_BATCH if device.type == "cuda" else CPU_BATCH).get(name, 2)
                steps = args.steps if device.type == "cuda" or name in ("cpu-small", "rvt-small") else max(2, args.steps - 1)
                row = measure(name, precision, device, steps, bs)
                rows.append(row)
                print(f"{dev:>4} {name:<10} {precision}: {row['ms_per_step']:9.1f} ms/step  {row['samples_per_s']:7.2f} samples/s"
                      f"  peak {row['peak_mib']:8.1f} MiB", flush=True)
    cols = ["device", "config", "method", "precision", "batch", "tokens", "params_M", "ms_per_step", "samples_per_s", "peak_mib"]
    print()
    print(markdown_table(rows, cols))
    write_json(args.json, {"threads": torch.get_num_threads(), "torch": torch.__version__, "rows": rows})


if __name__ == "__main__":
    main()
