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
import sys
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import named_sources, require_folders, write_json
from experiments.insertion_precision.decision_yaw import decision_samples, z_angle_deg
from vihe.data.samples import default_cache_dir
from vihe.geometry.se3 import (
    euler_to_matrix,
    make_transform,
    matrix_to_pose,
    pose_to_matrix,
    rotation_angle,
)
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


def approach_tilt(poses: torch.Tensor) -> dict:
    """How the gripper poses ``(N, 7)`` tilt: each approach axis's (z column's) angle from straight
    down, and (circular statistics over the poses tilted by more than 2 degrees, where the tilt
    has a direction) the tilt's azimuth less the fingers' (x column's) azimuth, degrees. A tilt
    that follows the yaw (the same offset for every pose) is what lets a turn about the fingers
    show in the pose itself."""
    R = pose_to_matrix(poses.double())[:, :3, :3]
    z, x = R[:, :, 2], R[:, :, 0]
    tilt = np.rad2deg(np.arccos(np.clip(-z[:, 2].numpy(), -1.0, 1.0)))
    offset = np.arctan2(z[:, 1], z[:, 0]).numpy() - np.arctan2(x[:, 1], x[:, 0]).numpy()
    tilted = tilt > 2.0
    row = {
        "tilt_deg_median": float(np.median(tilt)),
        "tilt_deg_range": [float(tilt.min()), float(tilt.max())],
        "tilted_poses": int(tilted.sum()),
    }
    if tilted.any():
        resultant = np.exp(1j * offset[tilted]).mean()
        row["tilt_direction_minus_finger_yaw_deg_mean"] = float(np.rad2deg(np.angle(resultant)))
        row["tilt_direction_minus_finger_yaw_deg_circular_std"] = float(
            np.rad2deg(np.sqrt(-2.0 * np.log(max(abs(resultant), 1e-12))))
        )
    return row


def wrapped(deg: np.ndarray) -> np.ndarray:
    return (deg + 180.0) % 360.0 - 180.0


def stage_readings(R_rig: torch.Tensor, R_answer: torch.Tensor, R_gt: torch.Tensor, frame: str) -> dict:
    """One stage's answer ``R_answer (B, 3, 3)`` on a rig at ``R_rig``, against the demonstrated
    ``R_gt``, each about the axis ``frame`` names (right of the rotation for ``gripper``, left for
    ``world``), degrees ``(B,)``: ``correction``, the turn the stage makes from its rig;
    ``yaw_error``, the turn left between its answer and the demonstrated rotation; ``angle``, the
    whole angle between them (its roll and pitch too)."""
    if frame == "gripper":
        correction, error = R_rig.transpose(-1, -2) @ R_answer, R_gt.transpose(-1, -2) @ R_answer
    else:
        correction, error = R_answer @ R_rig.transpose(-1, -2), R_answer @ R_gt.transpose(-1, -2)
    return {
        "correction": z_angle_deg(correction),
        "yaw_error": z_angle_deg(error),
        "angle": np.rad2deg(rotation_angle(R_answer.double(), R_gt.double()).cpu().numpy()),
    }


def read_turns(policy, batch: dict, turns: list[float], window: str, frame: str) -> dict[int, dict]:
    """Per in-hand stage, :func:`stage_readings` ``(T, B)`` each, for every turn of its rig at the
    demonstrated pose about the axis ``frame`` names."""
    language = policy.encode_language(batch["instruction"])
    proprio = policy.proprio_input(batch["proprio"], batch.get("gripper_pose"))
    gt = batch["pose"]
    R_gt = pose_to_matrix(gt.float())[:, :3, :3]
    out: dict[int, dict] = {}
    for turn in turns:
        rig = turned_pose(gt, turn, frame)
        with torch.no_grad():
            results = policy.run_stages(
                batch["points"], batch["colors"], batch["valid"], proprio, language, policy.config.num_stages,
                lambda _stage, _previous, rig=rig: rig, predict=True,
                target_position=gt[:, :3] if window == "truth" else None,
            )  # fmt: skip
        R_rig = pose_to_matrix(rig)[:, :3, :3]
        for r in results[1:]:
            R_answer = pose_to_matrix(r.pose.float().cpu())[:, :3, :3]
            for key, value in stage_readings(R_rig, R_answer, R_gt, frame).items():
                out.setdefault(r.stage, {}).setdefault(key, []).append(value)
    return {s: {k: np.stack(v) for k, v in parts.items()} for s, parts in out.items()}


def summary(turns: list[float], readings: dict) -> dict:
    """``readings``: :func:`stage_readings`' arrays ``(T, N)`` for turns ``(T,)``: the answered yaw's
    error against the demonstrated one per turn and overall (median of its size), the whole
    angle's median, the mean correction per turn, and the slope of the correction on -turn."""
    t = np.asarray(turns, dtype=np.float64)
    corrections, error = readings["correction"], np.abs(readings["yaw_error"])
    x = np.repeat(-t, corrections.shape[1])
    slope = float(np.polyfit(x, corrections.reshape(-1), 1)[0]) if np.ptp(x) > 0 else float("nan")
    return {
        "slope": slope,
        "yaw_err_deg_median": float(np.median(error)),
        "angle_err_deg_median": float(np.median(readings["angle"])),
        "by_turn": [
            {
                "turn_deg": float(turn),
                "yaw_err_deg_median": float(np.median(error[k])),
                "correction_deg_mean": float(np.rad2deg(np.angle(np.exp(1j * np.deg2rad(corrections[k])).mean()))),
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
    require_folders(args.data, distinct_names=True)
    sources = named_sources(args.policies)
    cache = args.cache or str(default_cache_dir())
    report: dict[str, dict] = {}
    for name, source in sources.items():
        policy = make_policy(source)
        policy.eval()
        # without a reader at the position both window rows would be the same run
        windows = args.windows if policy.config.reads_at_position() else ["decoded"]
        for folder in args.data:
            dataset, chosen = decision_samples(policy.config, folder, args.decision, cache)
            if not chosen:
                print(f"error: no sample of {folder} is asked at decision {args.decision}", file=sys.stderr)
                raise SystemExit(2)
            # one batch list per folder: every frame and window acts on the same loaded clouds
            starts = range(0, len(chosen), args.batch_size)
            batches = [dataset.batch(chosen[k : k + args.batch_size], random_instruction=False) for k in starts]
            tilt = approach_tilt(torch.cat([b["pose"] for b in batches]))
            print(
                f"{Path(folder).name}: the demonstrated poses tilt {tilt['tilt_deg_median']:.1f}° (median)", flush=True
            )
            rows: dict[str, dict] = {}
            for frame in args.frames:
                for window in windows:
                    parts: dict[int, dict] = {}
                    for batch in batches:
                        for stage, readings in read_turns(policy, batch, args.turns, window, frame).items():
                            for key, value in readings.items():
                                parts.setdefault(stage, {}).setdefault(key, []).append(value)
                    row = {
                        f"stage{s}": summary(args.turns, {k: np.concatenate(v, 1) for k, v in readings.items()})
                        for s, readings in parts.items()
                    }
                    rows.setdefault(frame, {})[window] = row
                    line = ", ".join(
                        f"{s} slope {v['slope']:.2f}, median {v['yaw_err_deg_median']:.1f}°" for s, v in row.items()
                    )
                    print(f"{name} on {Path(folder).name}, {frame} turns, windows at {window}: {line}", flush=True)
            report.setdefault(name, {})[Path(folder).name] = {"samples": len(chosen), "demonstrated_tilt": tilt, **rows}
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
