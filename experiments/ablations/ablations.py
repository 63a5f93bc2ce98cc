"""The paper's Table 2 ablations, retrained: each switch, and the full model as the reference row,
trained with the recipe's settings on a 4-task subset (two easy tasks, the two insertion tasks)
at one equal, smaller budget, then evaluated closed loop on the recipe's unseen seeds.

    .venv/bin/python -m experiments.ablations.ablations [--only full no_zoom ...] [--minutes 45] [--steps 2400]
    .venv/bin/python -m experiments.ablations.ablations --list

Every row is a ``benchmarks/recipe.py`` run of its own (``outputs/ablations/<row>``; results in
``experiments/ablations/results/ablation_<row>.json``), so the study resumes where it stopped and grows one
row per sitting: a row whose evaluation is complete is skipped, one that is half trained resumes.
The demonstrations are the recipe's (``outputs/recipe/demos``, 20 per task). The acting-only
ablations (inference from stage 0 or 1 with the same weights) are ``recipe.py --act-set`` rows of
the shipped policy instead.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

TASKS = ["PickCube-v1", "StackCube-v1", "PegInsertionSide-v1", "PlugCharger-v1"]
RECIPE = ["--set", "training.batch_size=8", "--set", "training.warmup_steps=200"]
ROWS = {
    "full": [],
    "no_cross_stage_attention": ["network.cross_stage_attention=false"],
    "absolute_refinement": ["action.relative_refinement=false"],
    "no_rope": ["network.rotary=false"],
    "no_zoom": ["rig.zoom=1"],
    "fixed_in_hand_rotation": ["rig.rotate_with_gripper=false"],
    "outside_in_cameras": ["rig.in_hand_placement=outside_in"],
}
"""Row name -> the switches it flips (``vihe.policies.vihe.configuration``'s ablation table)."""
CANDIDATES = {
    "location_features": ["action.rotation_feature_weights=location"],
    "world_xyz": ["network.xyz_frame=world"],
    "conv_kernel1": ["network.conv_kernel=1"],
    "gripper_rig_frame": ["rig.in_hand_frame=gripper"],
}
"""Other switches on the same protocol, against the ``full`` row (``--only NAME``; not run by
default): changes beyond the paper, and ``gripper_rig_frame``, the earlier in-hand rig frame (the gripper's own axes)
(the rig in the unturned gripper frame, so no in-hand view looks down the fingers)."""


def row_done(path: Path, episodes: int) -> bool:
    if not path.is_file():
        return False
    evaluations = json.loads(path.read_text()).get("evaluations", {})
    finals = [e for k, e in evaluations.items() if k.startswith("step_") and "+" not in k]
    return any(len(e.get("tasks", {})) == len(TASKS) and e.get("episodes") == episodes for e in finals)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--only", nargs="+", choices=[*ROWS, *CANDIDATES], help="these rows (default: every ablation, in order)"
    )
    parser.add_argument("--minutes", type=float, default=45.0, help="training budget of every row")
    parser.add_argument("--steps", type=int, default=2400, help="the schedule's length (what --minutes reaches)")
    parser.add_argument("--episodes", type=int, default=25)
    parser.add_argument("--demos", default=str(REPO / "outputs" / "recipe"), help="the recipe's --out (its demos)")
    parser.add_argument("--list", action="store_true", help="print the rows and their state, run nothing")
    args = parser.parse_args()
    results = HERE / "results"
    switch_table = {**ROWS, **CANDIDATES}
    for name in args.only or list(ROWS):
        path = results / f"ablation_{name}.json"
        done = row_done(path, args.episodes)
        if args.list or done:
            print(f"{name:28s} {' '.join(switch_table[name]) or '(the full model)':45s} {'done' if done else 'to run'}")
            continue
        trained = json.loads(path.read_text()).get("training", []) if path.is_file() else []
        left = args.minutes - sum(t["minutes"] for t in trained)  # the budget spans every sitting
        switches = [x for s in switch_table[name] for x in ("--set", s)]
        command = [
            sys.executable,
            "-m",
            "benchmarks.recipe",
            "--config",
            "cpu-small",
            *RECIPE,
            *switches,
            "--tasks",
            *TASKS,
            "--demos",
            "20",
            "--steps",
            str(args.steps),
            "--max-minutes",
            f"{max(left, 0.0):.2f}",
            "--episodes",
            str(args.episodes),
            "--out",
            args.demos,
            "--run-name",
            f"ablation-{name}",
            "--json",
            str(path),
        ]
        print(f"== {name}: {' '.join(command[2:])}", flush=True)
        if left > 0.5:
            subprocess.run([*command, "--train-only"], check=True, cwd=REPO)
        subprocess.run([*command, "--skip-train"], check=True, cwd=REPO)


if __name__ == "__main__":
    main()
