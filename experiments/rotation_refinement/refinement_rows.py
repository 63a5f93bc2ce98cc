"""Changes aimed at the stages' rotation, one switch per row: finer rotation classes for the
refinement stages (``action.refinement_rotation_span_deg``), the rig's pose as an input
(``network.rig_pose_input``), the heads' features pooled at a location rather than under the
predicted heatmap (``action.rotation_feature_weights=location``), soft rotation targets
(``action.rotation_label_sigma_deg``), a narrower scene yaw augmentation
(``augmentation.scene_rotation_deg``; ``rotation_prior.py`` says what a scene-blind answer meets),
world-frame xyz channels in the in-hand views (``network.xyz_frame=world``, the authors' rendering),
on the fixed offline protocol (``learning_protocol.py``: RLBench open_drawer episodes 0-3 train, the
unseen episodes 4-5 evaluate; 1200 steps of ``cpu-small`` at its preset settings, the
``lr_sweep.py`` rows ``b4-lr3e-3-w400@9496dc1`` and ``-seed1`` being the same protocol with the
full-circle classes). Rows run ``--jobs`` at a time and merge into one JSON; a row already there
is skipped.

    .venv/bin/python -m experiments.rotation_refinement.refinement_rows [--jobs 2] [--only NAME ...]
    .venv/bin/python -m experiments.rotation_refinement.refinement_rows --table
"""

from __future__ import annotations

import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import protocol_command, sweep_main

RESULTS = HERE / "results" / "refinement_rows.json"
REFERENCE = REPO / "experiments" / "learning_fixes" / "results" / "lr_sweep.json"
PRESET = ["training.batch_size=4", "training.lr=0.003", "training.warmup_steps=100"]

# name: (the row's switches, seed)
GRID: dict[str, tuple[tuple[str, ...], int]] = {
    "span90-seed0": (("action.refinement_rotation_span_deg=[90.0,90.0]",), 0),
    "span90-seed1": (("action.refinement_rotation_span_deg=[90.0,90.0]",), 1),
    "rig_pose-seed0": (("network.rig_pose_input=true",), 0),
    "rig_pose-seed1": (("network.rig_pose_input=true",), 1),
    "location-seed0": (("action.rotation_feature_weights=location",), 0),
    "location-seed1": (("action.rotation_feature_weights=location",), 1),
    "soft5-seed0": (("action.rotation_label_sigma_deg=5",), 0),
    "soft5-seed1": (("action.rotation_label_sigma_deg=5",), 1),
    "yaw15-seed0": (("augmentation.scene_rotation_deg=[0,0,15]",), 0),
    "yaw15-seed1": (("augmentation.scene_rotation_deg=[0,0,15]",), 1),
    "world_xyz-seed0": (("network.xyz_frame=world",), 0),
    "world_xyz-seed1": (("network.xyz_frame=world",), 1),
}
REFERENCE_ROWS = {0: "b4-lr3e-3-w400@9496dc1", 1: "b4-lr3e-3-w400-seed1@9496dc1"}
"""The full-circle rows of the same protocol, per seed (``lr_sweep.json``)."""


def command(name: str, threads: int) -> list[str]:
    switches, seed = GRID[name]
    sets = [*PRESET, f"training.seed={seed}", *switches]
    return protocol_command(name, 1200, RESULTS, REPO / "outputs" / "refinement_rows", threads, sets)


def table() -> str:
    """Per row, over every sample start of the unseen episodes: median translation (cm) / mean
    rotation (deg) per stage, stage 2's median rotation and its share within 1 cm and 10 deg."""
    rows = json.loads(RESULTS.read_text())["variants"] if RESULTS.is_file() else {}
    reference = json.loads(REFERENCE.read_text())["variants"] if REFERENCE.is_file() else {}
    lines = [
        ("| switch | seed | train min | stage 0 | stage 1 | stage 2 | stage 2 median deg | within 1 cm & 10° |"),
        "|---|---|---|---|---|---|---|---|",
    ]
    entries = [("(the preset)", seed, reference.get(name)) for seed, name in REFERENCE_ROWS.items()]
    entries += [(" ".join(f"`{s}`" for s in switches), seed, rows.get(name)) for name, (switches, seed) in GRID.items()]
    for switch, seed, row in sorted(entries, key=lambda e: e[1]):
        if row is None:
            continue
        a = row["all_frames"]
        cells = [
            f"{a[f'stage{s}']['trans_err_cm_median']:.1f} / {a[f'stage{s}']['rot_err_deg_mean']:.1f}" for s in range(3)
        ]
        lines.append(
            f"| {switch} | {seed} | {row['train_minutes']:.1f} | "
            + " | ".join(cells)
            + f" | {a['stage2']['rot_err_deg_median']:.1f} | {a['stage2']['within_1cm_10deg']:.2f} |"
        )
    return "\n".join(lines)


def main() -> None:
    sweep_main(__doc__, GRID, command, RESULTS, REPO / "outputs" / "refinement_rows", table)


if __name__ == "__main__":
    main()
