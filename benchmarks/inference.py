"""Inference latency of one keyframe decision (batch 1) with 1, 2 and 3 stages, split into
render (rasterise + network input), network (transformer + decoder) and head (action heads +
candidate-point argmax). CPU, and CUDA when present.

    .venv/bin/python -m benchmarks.inference [--configs cpu-small paper rvt pretrained] [--repeats 10] [--json OUT]

A config named ``pretrained`` or ``pretrained:<name>``, or a saved policy's folder (a run or
checkpoint, e.g. an older pair under ``experiments/recipe_variants/weights/``), is timed with its
weights; a preset name at random weights.
At every config's full depth ``ensemble_ms`` is the decision with the test-time ensemble
(``action.test_time_yaws_deg``, ``--ensemble-yaws``: the decision plus the turned copies' batched
pass and the consensus).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]

from benchmarks.common import (
    Stopwatch,
    add_common_arguments,
    markdown_table,
    scene_batch,
    setup_devices,
    sync,
    write_json,
)
from vihe.config import apply_overrides
from vihe.policies.vihe.configuration import load_config
from vihe.policies.vihe.policy import VIHEPolicy


def build(name: str, stages: int, device, extra: tuple[str, ...] = ()) -> VIHEPolicy:
    """A preset at random weights, or a saved policy (``pretrained[:<name>]`` or a folder)."""
    overrides = [f"inference_stages={stages}", *extra]
    if name.startswith("pretrained") or Path(name).is_dir():
        return VIHEPolicy.from_pretrained(name, device=device, overrides=overrides).eval()
    torch.manual_seed(0)
    return VIHEPolicy(apply_overrides(load_config(name), overrides)).to(device).eval()


def ensemble_ms(name, args, gripper, stages, device, yaws, repeats) -> float:
    """Median ms of one decision plus its ensemble over ``yaws`` (batch 1)."""
    policy = build(name, stages, device, (f"action.test_time_yaws_deg={list(yaws)}",))
    times = []
    for k in range(repeats + 2):
        sync(device)
        t0 = time.perf_counter()
        last = policy.act(*args, num_stages=stages, gripper_pose=gripper)[-1]
        policy.turned_consensus(*args, gripper, last)
        sync(device)
        if k >= 2:  # warm-up
            times.append(time.perf_counter() - t0)
    return round(float(np.median(times)) * 1e3, 2)


def measure(name, stages, device, repeats, yaws=()):
    policy = build(name, stages, device)
    config = policy.config
    batch, source = scene_batch(config, 1, device)
    args = (batch["points"], batch["colors"], batch["valid"], batch["proprio"], batch["language"])
    with torch.no_grad():
        for _ in range(2):
            policy.act(*args, num_stages=stages, gripper_pose=batch["gripper_pose"])
        split = {"render": [], "network": [], "head": []}
        totals = []
        for _ in range(repeats):
            t: dict = {}
            policy.act(*args, num_stages=stages, on_lap=Stopwatch(t, device), gripper_pose=batch["gripper_pose"])
            for k, values in split.items():
                values.append(t[k])
            sync(device)
            t0 = time.perf_counter()
            policy.act(*args, num_stages=stages, gripper_pose=batch["gripper_pose"])
            sync(device)
            totals.append(time.perf_counter() - t0)
        full = stages == config.num_stages and yaws
        ensemble = ensemble_ms(name, args, batch["gripper_pose"], stages, device, yaws, repeats) if full else None
    med = {k: float(np.median(v)) * 1e3 for k, v in split.items()}
    return {
        "device": device.type,
        "config": name,
        "stages": stages,
        "image_px": config.rig.image_size,
        "candidates": (config.network.candidate_resolution or config.rig.image_size) ** 3,
        "total_ms": round(float(np.median(totals)) * 1e3, 2),
        "render_ms": round(med["render"], 2),
        "network_ms": round(med["network"], 2),
        "head_ms": round(med["head"], 2),
        "ensemble_ms": ensemble,
        "ensemble_yaws_deg": list(yaws) if ensemble is not None else None,
        "data": source,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(parser, ["cpu-small", "paper", "rvt"], "inference")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument(
        "--ensemble-yaws", type=float, nargs="*", default=[-20.0, -10.0, 10.0, 20.0], help="none: no ensemble rows"
    )
    args = parser.parse_args()
    devices = setup_devices(args)
    rows = []
    for dev in devices:
        for name in args.configs:
            max_stages = build(name, 1, torch.device("cpu")).config.num_stages
            for stages in range(1, max_stages + 1):
                row = measure(name, stages, torch.device(dev), args.repeats, tuple(args.ensemble_yaws))
                rows.append(row)
                print(
                    f"{dev:>4} {name:<10} {stages} stage(s): {row['total_ms']:8.1f} ms (render {row['render_ms']:.1f}, "
                    f"network {row['network_ms']:.1f}, head {row['head_ms']:.1f})"
                    + (f"; with the ensemble {row['ensemble_ms']:.1f} ms" if row["ensemble_ms"] is not None else ""),
                    flush=True,
                )
    print()
    print(
        markdown_table(
            rows,
            ["device", "config", "stages", "image_px", "total_ms", "render_ms", "network_ms", "head_ms", "ensemble_ms"],
        )
    )
    write_json(args.json, {"threads": torch.get_num_threads(), "torch": torch.__version__, "batch": 1, "rows": rows})


if __name__ == "__main__":
    main()
