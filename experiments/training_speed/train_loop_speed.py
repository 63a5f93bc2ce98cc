"""Seconds per step of the real training loop (``vihe.training.loop.train``) on real data, and what
reading a batch from the sample cache costs, cold and warm.

    .venv/bin/python -m experiments.training_speed.train_loop_speed --data outputs/recipe-v2/demos/*-v1 \
        [--config cpu-small] [--set training.batch_size=8] [--steps 60] [--seed 0] [--json OUT]

``train_throughput.py`` times one step on one warm batch; this times the loop as a recipe runs it:
``--steps`` steps from scratch into a temporary run folder (the samples of each step drawn from
the whole cache, so a cache larger than the page cache is read from disk), the data sampled as
training samples it. ``--seed`` sets ``training.seed``: use a different one per repetition, or the
second run finds the first one's samples in the page cache. Batch reads: ``SampleDataset.batch``
of ``batch_size`` random samples, timed on fresh indices (cold: mostly from disk when the cache
exceeds memory) and the same indices again (warm: the copy and padding alone).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import write_json


def batch_reads(train_set, batch_size: int, seed: int, reps: int = 10) -> dict:
    """Milliseconds per ``batch`` call: new random indices (cold) and the same indices again (warm)."""
    g = torch.Generator().manual_seed(10_000 + seed)
    cold, warm = [], []
    for _ in range(reps):
        idx = torch.randint(len(train_set), (batch_size,), generator=g)
        for times in (cold, warm):
            t0 = time.perf_counter()
            train_set.batch(idx, sample_seeds=list(range(batch_size)))
            times.append(1e3 * (time.perf_counter() - t0))
    return {"cold_ms": round(float(np.median(cold)), 1), "warm_ms": round(float(np.median(warm)), 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", nargs="+", required=True)
    parser.add_argument("--config", default="cpu-small")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    from vihe.training.loop import load_datasets, load_training_config, train

    config, _ = load_training_config(args.config, args.data, [*args.set, f"training.seed={args.seed}"])
    train_set = load_datasets(config.policy, args.data, None, progress=False)
    reads = batch_reads(train_set, config.training.batch_size, args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        summary = train(config, args.data, Path(tmp) / "run", args.steps, progress=False)
    result = {
        "config": args.config,
        "set": args.set,
        "seed": args.seed,
        "samples": len(train_set),
        "steps": summary.steps,
        "s_per_step": round(summary.seconds / summary.steps, 3),
        "batch_read": reads,
        "threads": torch.get_num_threads(),
    }
    print(result)
    if args.json:
        write_json(args.json, result)


if __name__ == "__main__":
    main()
