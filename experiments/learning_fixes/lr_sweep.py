"""Learning rate, warm-up and batch size of ``cpu-small``, chosen from a measured sweep.

Every row trains ``cpu-small`` on the fixed offline protocol (``learning_protocol.py``: RLBench
open_drawer episodes 0-3, evaluated on the unseen episodes 4-5) with the same number of
*samples* (4800: the 1200-step protocol at batch 4), so a larger batch takes proportionally fewer
steps and costs about the same CPU time. Warm-up is given in samples too, so it covers the same
part of training whatever the batch. Rows run ``--jobs`` at a time with one torch thread each and
merge into one JSON; a row already there is skipped, so the sweep resumes.

    .venv/bin/python -m experiments.learning_fixes.lr_sweep [--jobs 2] [--only NAME ...]
    .venv/bin/python -m experiments.learning_fixes.lr_sweep --table      # the README's table
"""

from __future__ import annotations

import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import protocol_command, sweep_main

RESULTS = HERE / "results" / "lr_sweep.json"
SAMPLES = 4800

# name: (batch, lr, warm-up samples, seed); seed 1 repeats a row, because one seed's spread is as
# large as the differences the sweep looks for. The default is cpu-small's preset before the sweep
# (batch 4, lr 3e-3, 100 warm-up steps); the paper's rule is lr = 1e-4 x batch (LAMB's linear
# scaling): 4e-4 at batch 4, far below what a budget of a thousand steps needs (README).
GRID: dict[str, tuple[int, float, int, int]] = {
    "b4-lr3e-3-w400": (4, 3e-3, 400, 0),
    "b4-lr3e-3-w400-seed1": (4, 3e-3, 400, 1),
    "b4-lr1.5e-3-w400": (4, 1.5e-3, 400, 0),
    "b4-lr6e-3-w400": (4, 6e-3, 400, 0),
    "b4-lr3e-3-w1200": (4, 3e-3, 1200, 0),
    "b8-lr3e-3-w400": (8, 3e-3, 400, 0),
    "b8-lr6e-3-w400": (8, 6e-3, 400, 0),
    "b4-lr1.5e-3-w400-seed1": (4, 1.5e-3, 400, 1),
    "b4-lr6e-3-w400-seed1": (4, 6e-3, 400, 1),
    "b8-lr3e-3-w400-seed1": (8, 3e-3, 400, 1),
    "b8-lr6e-3-w400-seed1": (8, 6e-3, 400, 1),
    # The preset again after the CPU speed work (9496dc1: explicit bf16 attention, channels-last
    # convolutions, culled in-hand renders): the same protocol, to show that the fit is unchanged.
    "b4-lr3e-3-w400@9496dc1": (4, 3e-3, 400, 0),
    "b4-lr3e-3-w400-seed1@9496dc1": (4, 3e-3, 400, 1),
}


def command(name: str, threads: int) -> list[str]:
    batch, lr, warmup, seed = GRID[name]
    sets = [
        f"training.batch_size={batch}",
        f"training.lr={lr}",
        f"training.warmup_steps={warmup // batch}",
        f"training.seed={seed}",
    ]
    out = REPO / "outputs" / "lr_sweep"
    # --keep-every: the checkpoints experiments/learning_fixes/offline_curve.py evaluates
    return protocol_command(name, SAMPLES // batch, RESULTS, out, threads, sets, "--keep-every", "200")


def _cell(report: dict, stage: int) -> str:
    s = report[f"stage{stage}"]
    return f"{s['trans_err_cm_median']:.1f} / {s['rot_err_deg_mean']:.1f}"


def table() -> str:
    """Per row: median translation (cm) / mean rotation (deg) per stage over every sample start of
    the unseen episodes, stage 2's share within 1 cm and 10 deg, its open accuracy, and stage 2 on
    the keyframe decisions alone."""
    data = json.loads(RESULTS.read_text())["variants"]
    lines = [
        (
            "| batch, lr, warm-up samples, seed | steps | train min | stage 0 | stage 1 | stage 2 "
            "| within 1 cm & 10° | open acc | keyframes: stage 2 |"
        ),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, (batch, lr, warmup, seed) in GRID.items():
        if name not in data:
            continue
        row, every = data[name], data[name]["all_frames"]
        code = f" (code {name.split('@')[1]})" if "@" in name else ""
        lines.append(
            f"| {batch}, {lr:g}, {warmup}, {seed}{code} | {row['steps']} | {row['train_minutes']:.1f} | "
            + " | ".join(_cell(every, s) for s in range(3))
            + f" | {every['stage2']['within_1cm_10deg']:.2f} | {every['stage2']['open_acc']:.2f} | "
            + _cell(row, 2)
            + " |"
        )
    return "\n".join(lines)


def main() -> None:
    sweep_main(__doc__, GRID, command, RESULTS, REPO / "outputs" / "lr_sweep", table)


if __name__ == "__main__":
    main()
