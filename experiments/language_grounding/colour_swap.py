"""Does the colour word move the answer? Every keyframe of colour-task demonstrations, acted on
once per variation's instruction of its task (the same scene, only the words swapped): how far
apart the answers' positions lie, and whether the demonstration's own instruction gives the answer
closest to the demonstrated one.

A policy that ignores the words answers the same position whatever it is told (spread 0, the own
instruction closest by chance); one that follows them moves its answer to the cube each
instruction names. Reported for every keyframe and for each episode's first decision alone (the
approach to the cube to move, where only the words can decide; later decisions with the cube in
hand have one answer whatever is said, and PickColorCube's target is the same for every variation).

    .venv/bin/python -m experiments.language_grounding.colour_swap --policy RUN_OR_CHECKPOINT \\
        --data outputs/recipe-dr/demos/PickColorCube-v1 outputs/recipe-dr/demos/PushColorCube-v1 \\
        --json experiments/language_grounding/results/colour_swap_NAME.json
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import require_folders, write_json


def swap_metrics(positions: np.ndarray, truth: np.ndarray, own: np.ndarray) -> dict:
    """``positions (K, I, 3)``: keyframe k's answer under instruction i; ``truth (K, 3)``: the
    demonstrated position; ``own (K,)``: the index of each keyframe's own instruction. Returns the
    median and mean spread (largest distance between two instructions' answers, cm), the own
    instruction's error and the other instructions' (cm, median), and the share of keyframes where
    the own instruction's answer is the closest to the truth (ties count as not)."""
    positions, truth, own = np.asarray(positions, float), np.asarray(truth, float), np.asarray(own, int)
    pairwise = np.linalg.norm(positions[:, :, None] - positions[:, None, :], axis=-1)
    spread = pairwise.max(axis=(1, 2)) * 100
    error = np.linalg.norm(positions - truth[:, None], axis=-1) * 100  # (K, I)
    k = np.arange(len(own))
    own_error = error[k, own]
    others = np.where(np.arange(error.shape[1])[None] == own[:, None], np.inf, error)
    return {
        "keyframes": len(own),
        "spread_cm_median": float(np.median(spread)),
        "spread_cm_mean": float(np.mean(spread)),
        "own_error_cm_median": float(np.median(own_error)),
        "other_error_cm_median": float(np.median(others[np.isfinite(others)])),
        "own_closest": float(np.mean(own_error < others.min(axis=1))),
    }


def swap_report(policy, dataset, texts: list[str], indices=None) -> dict:
    """Act on samples ``indices`` of ``dataset`` (all by default) once per instruction of ``texts``
    (the task's variations, canonical wordings): :func:`swap_metrics` per stage, over every sample
    and over the first decisions alone (``first_decision``; when some samples are first decisions
    and some are not)."""
    per_stage: dict[int, list] = {}
    truth, own, decision = [], [], []
    was_training = policy.training
    policy.eval()
    with torch.no_grad():
        for idx in range(len(dataset)) if indices is None else indices:
            decision.append(dataset.decision(idx))
            batch = dataset.batch([idx] * len(texts), random_instruction=False)
            # the episode's first instruction is its variation's canonical one
            own.append(texts.index(batch["instruction"][0]))
            results = policy.act(
                batch["points"], batch["colors"], batch["valid"], batch["proprio"], texts,
                gripper_pose=batch["gripper_pose"],
            )  # fmt: skip
            for r in results:
                per_stage.setdefault(r.stage, []).append(r.pose[:, :3].cpu().numpy())
            truth.append(batch["pose"][0, :3].numpy())
    policy.train(was_training)
    first = np.array(decision) == 0
    report = {f"stage{s}": swap_metrics(np.stack(p), np.stack(truth), np.array(own)) for s, p in per_stage.items()}
    if first.any() and not first.all():
        report["first_decision"] = {
            f"stage{s}": swap_metrics(np.stack(p)[first], np.stack(truth)[first], np.array(own)[first])
            for s, p in per_stage.items()
        }
    return report


def main(argv: list[str] | None = None) -> None:
    from vihe.policies.factory import make_policy
    from vihe.sim.maniskill import COLOR_TASKS as TASKS
    from vihe.training.loop import load_datasets

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", required=True)
    parser.add_argument("--data", nargs="+", required=True, help="colour-task folders of demonstrations")
    parser.add_argument("--json", required=True)
    args = parser.parse_args(argv)
    require_folders(args.data)
    for folder in args.data:
        if Path(folder).name not in TASKS or len(TASKS[Path(folder).name].task_variations) < 2:
            raise SystemExit(f"--data {folder}: not the folder of a task with variations")
    policy = make_policy(args.policy)
    policy.eval()
    report = {"policy": args.policy, "data": args.data, "tasks": {}}
    with tempfile.TemporaryDirectory() as cache:
        for folder in args.data:
            task = Path(folder).name
            texts = [v.instruction for v in TASKS[task].task_variations]
            dataset = load_datasets(policy.config, [folder], cache, keyframes_only=True, progress=False)
            report["tasks"][task] = swap_report(policy, dataset, texts)
            print(task, report["tasks"][task], flush=True)
    write_json(args.json, report)


if __name__ == "__main__":
    main()
