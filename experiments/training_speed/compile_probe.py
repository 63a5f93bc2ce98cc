"""Does ``torch.compile`` (inductor) speed up a ``cpu-small`` training step? A probe, not a
feature: compiles the chosen submodule classes in place and times the step as
``train_throughput.py`` does (bf16 autocast, batch 4, the same scene batch).

    .venv/bin/python -m experiments.training_speed.compile_probe \
        [--modules AttentionBlock PatchEmbedding HeatmapDecoder]

Prints the median of 6 steps after 2 warm-up steps (the compile happens in the warm-up), first
uncompiled, then compiled. Run it on an idle machine: the step time varies ~7% run to run here.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import scene_batch
from benchmarks.train_throughput import one_step
from vihe.policies.vihe import modeling
from vihe.policies.vihe.policy import VIHEPolicy
from vihe.training.config import load_train_config
from vihe.training.optim import build_optimizer


def step_ms(kinds: tuple[type, ...]) -> tuple[float, float]:
    """-> (warm-up seconds, median ms per step) with the modules of ``kinds`` compiled."""
    run = load_train_config("cpu-small")
    torch.manual_seed(0)
    policy = VIHEPolicy(run.policy).train()
    for module in policy.modules():
        if kinds and isinstance(module, kinds):
            module.compile(dynamic=False)
    optimizer = build_optimizer(policy.parameters(), run.training)
    batch, _ = scene_batch(run.policy, 4, torch.device("cpu"))
    g = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    for _ in range(2):
        one_step(policy, optimizer, batch, "bf16", torch.device("cpu"), g)
    warm = time.perf_counter() - t0
    times = []
    for _ in range(6):
        t0 = time.perf_counter()
        one_step(policy, optimizer, batch, "bf16", torch.device("cpu"), g)
        times.append(time.perf_counter() - t0)
    return warm, 1000 * sorted(times)[3]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--modules", nargs="+", default=["PatchEmbedding", "HeatmapDecoder"])
    args = parser.parse_args()
    kinds = tuple(getattr(modeling, name) for name in args.modules)
    for label, chosen in (("eager", ()), ("compiled " + " ".join(args.modules), kinds)):
        warm, ms = step_ms(chosen)
        print(f"{label}: {ms:.0f} ms/step (warm-up {warm:.1f} s)", flush=True)


if __name__ == "__main__":
    main()
