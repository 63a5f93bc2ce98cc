"""Does each in-hand stage read back a turn of its rig, on real keyframes? The instrument between
the rotation probe (synthetic scenes) and closed loop.

    .venv/bin/python -m experiments.insertion_precision.turn_reading \\
        --policies turns=outputs/recipe-dr/run-plugcharger-window-turns60/checkpoints/step_0002400 \\
        --data outputs/recipe-dr/demos/PlugCharger-v1 --turns -40 -20 0 20 40 \\
        --json experiments/insertion_precision/results/turn_reading.json

For every sample of one decision (default the first) and every turn ``d`` (degrees), each in-hand
rig is attached at the demonstrated pose turned by ``d`` (no shift), and the stage answers a
correction relative to it. Two axes to turn about: ``gripper``, the fingers' own axis, as
``augmentation.in_hand_rotation_frame=gripper`` turns the rigs in training, and ``world``, the
vertical, as stage 0's yaw classes err (where the gripper is tilted the two differ: a turn about
the fingers leaves the approach axis where the demonstration had it). Two places for the
``window`` reader's (and ``location`` features') windows: ``truth``, the demonstrated position, as
in training, and ``decoded``, the stage's own decoded position, as when acting. A stage that reads
the turn answers the demonstrated yaw whatever ``d`` (its correction undoes ``d``); one that does
not answers ``d`` off. Per stage: the median error of the answered yaw against the demonstrated
one, per turn and overall, the mean correction per turn, and the slope of the correction on
``-d`` (1: the turn read whole, 0: not at all).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import named_sources, require_folders, write_json
from experiments.insertion_precision.decision_yaw import decision_samples
from vihe.data.samples import default_cache_dir
from vihe.geometry.se3 import euler_to_matrix, make_transform, matrix_to_euler, matrix_to_pose, pose_to_matrix
from vihe.policies.factory import make_policy

WINDOWS = ("truth", "decoded")
FRAMES = ("gripper", "world")


def turned_pose(pose: torch.Tensor, turn_deg: float, frame: str = "gripper") -> torch.Tensor:
    """``pose (B, 7)`` turned by ``turn_deg`` about its own z axis (``gripper``: the fingers' axis,
    as ``augmentation.in_hand_rotation_frame=gripper`` turns in training) or about the world's
    vertical (``world``, as a stage-0 yaw class turns it), in place, ``(B, 7)``."""
    T = pose_to_matrix(pose.float())
    D = euler_to_matrix(torch.tensor([[0.0, 0.0, np.deg2rad(turn_deg)]], dtype=torch.float32)).expand(len(pose), 3, 3)
    R = T[:, :3, :3] @ D if frame == "gripper" else D @ T[:, :3, :3]
    return matrix_to_pose(make_transform(R, T[:, :3, 3]))


def wrapped(deg: np.ndarray) -> np.ndarray:
    return (deg + 180.0) % 360.0 - 180.0


def read_turns(policy, batch: dict, turns: list[float], window: str, frame: str) -> dict[int, np.ndarray]:
    """Per in-hand stage, the turn (degrees, about the axis ``frame`` names) that its correction
    undoes, ``(T, B)``, for each turn of its rig at the demonstrated pose: the answered pose against
    the rig's, ``-turn`` for a stage that reads the turn whole, 0 for one that keeps its rig's."""
    language = policy.encode_language(batch["instruction"])
    proprio = policy.proprio_input(batch["proprio"], batch.get("gripper_pose"))
    gt = batch["pose"]
    out: dict[int, list] = {}
    for turn in turns:
        rig = turned_pose(gt, turn, frame)
        with torch.no_grad():
            results = policy.run_stages(
                batch["points"], batch["colors"], batch["valid"], proprio, language, policy.config.num_stages,
                lambda _stage, _previous, rig=rig: rig, predict=True,
                target_position=gt[:, :3] if window == "truth" else None,
            )  # fmt: skip
        for r in results[1:]:
            answer = pose_to_matrix(r.pose.float())[:, :3, :3]
            # the correction in the frame the turn was made in (right of the rig for gripper turns)
            if frame == "gripper":
                correction = r.R_reference.transpose(-1, -2) @ answer
            else:
                correction = answer @ r.R_reference.transpose(-1, -2)
            out.setdefault(r.stage, []).append(np.rad2deg(matrix_to_euler(correction.double().cpu())[:, 2].numpy()))
    return {s: np.stack(v) for s, v in out.items()}


def summary(turns: list[float], corrections: np.ndarray) -> dict:
    """``corrections (T, N)`` degrees, for turns ``(T,)``: the answered yaw's error against the
    demonstrated one (``turn + correction``), per turn, and the slope of correction on -turn."""
    t = np.asarray(turns, dtype=np.float64)
    error = np.abs(wrapped(t[:, None] + corrections))
    x = np.repeat(-t, corrections.shape[1])
    y = wrapped(corrections).reshape(-1)
    slope = float(np.polyfit(x, y, 1)[0]) if np.ptp(x) > 0 else float("nan")
    return {
        "slope": slope,
        "yaw_err_deg_median": float(np.median(error)),
        "by_turn": [
            {
                "turn_deg": float(turn),
                "yaw_err_deg_median": float(np.median(error[k])),
                "correction_deg_mean": float(wrapped(corrections[k]).mean()),
            }
            for k, turn in enumerate(turns)
        ],
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policies", nargs="+", default=["pretrained"], help="SOURCE or NAME=SOURCE")
    parser.add_argument("--data", nargs="+", required=True, help="task folders of demonstrations")
    parser.add_argument("--decision", type=int, default=0, help="which keyframe decision (0: the first)")
    parser.add_argument("--turns", type=float, nargs="+", default=[-40.0, -20.0, 0.0, 20.0, 40.0])
    parser.add_argument("--frames", nargs="+", choices=FRAMES, default=list(FRAMES), help="axes the rigs turn about")
    parser.add_argument("--windows", nargs="+", choices=WINDOWS, default=list(WINDOWS), help="where windows read")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--cache", default=None, help="preprocessing cache (default: vihe train's)")
    parser.add_argument("--json", required=True)
    args = parser.parse_args(argv)
    require_folders(args.data)
    sources = named_sources(args.policies)
    cache = args.cache or str(default_cache_dir())
    report: dict[str, dict] = {}
    for name, source in sources.items():
        policy = make_policy(source)
        policy.eval()
        for folder in args.data:
            dataset, chosen = decision_samples(policy.config, folder, args.decision, cache)
            rows: dict[str, dict] = {}
            for frame in args.frames:
                for window in args.windows:
                    parts: dict[int, list] = {}
                    for start in range(0, len(chosen), args.batch_size):
                        batch = dataset.batch(chosen[start : start + args.batch_size], random_instruction=False)
                        for stage, c in read_turns(policy, batch, args.turns, window, frame).items():
                            parts.setdefault(stage, []).append(c)
                    row = {f"stage{s}": summary(args.turns, np.concatenate(c, 1)) for s, c in parts.items()}
                    rows.setdefault(frame, {})[window] = row
                    line = ", ".join(
                        f"{s} slope {v['slope']:.2f}, median {v['yaw_err_deg_median']:.1f}°" for s, v in row.items()
                    )
                    print(
                        f"{name} on {Path(folder).name} ({len(chosen)} samples), {frame} turns, windows at {window}: "
                        f"{line}",
                        flush=True,
                    )
            report.setdefault(name, {})[Path(folder).name] = {"samples": len(chosen), **rows}
    write_json(
        args.json,
        {
            "data": args.data,
            "decision": args.decision,
            "turns_deg": args.turns,
            "frames": args.frames,
            "windows": args.windows,
            "sources": sources,
            "policies": report,
        },
    )


if __name__ == "__main__":
    main()
