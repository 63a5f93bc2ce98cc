"""What each stage answers for the yaw of one decision (default the first, the pre-grasp pose),
against the demonstration's, on the keyframes of insertion demonstrations: does the policy read
the object's yaw from the scene, or answer a few fixed yaws whatever the scene?

    .venv/bin/python -m experiments.insertion_precision.decision_yaw \\
        --policies window=outputs/recipe-dr/run-insertion-window/checkpoints/step_0002400 \\
        --data outputs/insertion/demos70000/PlugCharger-v1 \\
        --json experiments/insertion_precision/results/decision_yaw.json

Per policy, task and stage: each sample's demonstrated and answered yaw (the extrinsic z angle of
the gripper's rotation, degrees), the circular correlation between them (1: read, about 0: not),
the median error, and how many distinct 5° answers the stage gives.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import named_sources, require_folders, write_json
from vihe.geometry.se3 import matrix_to_euler, quat_to_matrix
from vihe.policies.factory import make_policy
from vihe.training.loop import load_datasets


def z_angle_deg(R: torch.Tensor) -> np.ndarray:
    """The extrinsic z Euler angle of rotations ``(B, 3, 3)``, degrees ``(B,)``."""
    return np.rad2deg(matrix_to_euler(R.double().cpu())[:, 2].numpy())


def yaw_deg(quaternions: torch.Tensor) -> np.ndarray:
    """(B, 4) xyzw -> (B,) extrinsic z angle, degrees."""
    return z_angle_deg(quat_to_matrix(quaternions.double()))


def circular_correlation(a_deg: np.ndarray, b_deg: np.ndarray) -> float:
    """Fisher and Lee's circular correlation of two sets of angles (1: the same up to a shift,
    about 0: unrelated); 0.0 where either is constant."""
    a, b = np.deg2rad(a_deg), np.deg2rad(b_deg)
    da = np.sin(a - np.angle(np.exp(1j * a).mean()))
    db = np.sin(b - np.angle(np.exp(1j * b).mean()))
    denominator = np.sqrt((da**2).sum() * (db**2).sum())
    return float((da * db).sum() / denominator) if denominator > 1e-12 else 0.0


def stage_summary(target: np.ndarray, answer: np.ndarray) -> dict:
    error = np.abs((answer - target + 180.0) % 360.0 - 180.0)
    return {
        "correlation": circular_correlation(target, answer),
        "yaw_err_deg_median": float(np.median(error)),
        "distinct_answers_5deg": len(np.unique(np.round(answer / 5.0) % 72)),
        "target_deg": [round(float(v), 2) for v in target],
        "answer_deg": [round(float(v), 2) for v in answer],
    }


def decision_samples(config, folder: str, decision: int, cache: str):
    """The keyframe samples of ``folder`` (read with ``config``'s data settings) and the indices of
    those asked at the ``decision``-th decision of their episode."""
    dataset = load_datasets(config, [folder], cache, keyframes_only=True, progress=False)
    return dataset, dataset.indices_at_decision(decision)


def decision_yaws(policy, folder: str, decision: int, cache: str, batch_size: int = 4) -> dict:
    """Every stage's answered yaw for the ``decision``-th keyframe decision of each episode."""
    dataset, chosen = decision_samples(policy.config, folder, decision, cache)
    targets, answers = [], {}
    for start in range(0, len(chosen), batch_size):
        batch = dataset.batch(chosen[start : start + batch_size], random_instruction=False)
        with torch.no_grad():
            results = policy.act(
                batch["points"], batch["colors"], batch["valid"], batch["proprio"], batch["instruction"],
                gripper_pose=batch["gripper_pose"],
            )  # fmt: skip
        targets.append(yaw_deg(batch["pose"][:, 3:]))
        for r in results:
            answers.setdefault(f"stage{r.stage}", []).append(yaw_deg(r.pose[:, 3:].cpu()))
    target = np.concatenate(targets)
    return {"samples": len(chosen), **{s: stage_summary(target, np.concatenate(a)) for s, a in answers.items()}}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policies", nargs="+", default=["pretrained"], help="SOURCE or NAME=SOURCE")
    parser.add_argument("--data", nargs="+", required=True, help="task folders of demonstrations")
    parser.add_argument("--decision", type=int, default=0, help="which keyframe decision (0: the first)")
    parser.add_argument("--json", required=True)
    args = parser.parse_args(argv)
    require_folders(args.data, distinct_names=True)
    sources = named_sources(args.policies)
    report: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as cache:
        for name, source in sources.items():
            policy = make_policy(source)
            policy.eval()
            for folder in args.data:
                result = decision_yaws(policy, folder, args.decision, cache)
                report.setdefault(name, {})[Path(folder).name] = result
                line = ", ".join(
                    f"{s} r={v['correlation']:.2f} median {v['yaw_err_deg_median']:.1f}° "
                    f"({v['distinct_answers_5deg']} answers)"
                    for s, v in result.items()
                    if s.startswith("stage")
                )
                print(f"{name} on {Path(folder).name} ({result['samples']} samples): {line}", flush=True)
    write_json(args.json, {"data": args.data, "decision": args.decision, "sources": sources, "policies": report})


if __name__ == "__main__":
    main()
