"""Offline evaluation: predicted keyframe actions against the recorded ones, per stage.

Every keyframe sample (frame 0 and every keyframe but the last, to the next keyframe) is run
through the acting path (each in-hand rig at the previous stage's prediction). Per stage ``s``:
translation error (cm, mean and median), rotation error (degrees, geodesic; and per axis of the
recorded gripper frame, median and 90th percentile of the absolute extrinsic xyz Euler angles of
the error rotation, where z turns about the fingers), gripper-open and collision accuracy, and
the fractions of samples within 1 cm and 10 degrees and within 3 mm and 2.5 degrees (insertion's
tolerances), and the same rotation and translation figures per decision (``by_decision``: the
k-th keyframe decision of an episode, as a rollout makes it). With
``action.test_time_yaws_deg`` the report also has ``ensemble``: the same figures for the consensus
of the last stage's answer and the turned scenes' answers, which is what the policy acts on.
"""

from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from vihe.data.samples import SampleDataset
from vihe.geometry.se3 import matrix_to_euler, quat_angle, quat_to_matrix


@torch.no_grad()
def evaluate_offline(
    policy, dataset: SampleDataset, batch_size: int = 4, num_stages: int | None = None, progress: bool = True
) -> dict:
    """``-> {"samples": n, "stage0": {...}, "stage1": {...}, ...}`` (one entry per stage run)."""
    was_training = policy.training
    policy.eval()
    n_stages = num_stages or policy.config.num_stages
    device = policy.device
    errs = {s: {"t": [], "r": [], "axes": [], "open": [], "coll": []} for s in range(n_stages)}
    ensemble = bool(policy.config.action.test_time_yaws_deg)
    if ensemble:
        errs["ensemble"] = {"t": [], "r": [], "axes": [], "open": [], "coll": []}
    steps = []
    order = range(0, len(dataset), batch_size)
    for start in tqdm(order, desc="offline eval", unit="batch", disable=not progress, leave=False):
        batch = dataset.batch(range(start, min(len(dataset), start + batch_size)), random_instruction=False)
        inputs = (
            batch["points"].to(device),
            batch["colors"].to(device),
            batch["valid"].to(device),
            batch["proprio"].to(device),
            batch["instruction"],
        )
        gripper = batch["gripper_pose"].to(device)
        results = policy.act(*inputs, num_stages=n_stages, gripper_pose=gripper)
        gt = batch["pose"].to(device)
        steps.append(batch["step"])
        answers = [(r.stage, r.pose, r.logits["open"].argmax(-1), r.logits["collision"].argmax(-1)) for r in results]
        if ensemble:
            pose, open_p, collision_p, _ = policy.turned_consensus(*inputs, gripper, results[-1])
            answers.append(("ensemble", pose.to(device), (open_p > 0.5).long(), (collision_p > 0.5).long()))
        for key, pose, open_, collision in answers:
            e = errs[key]
            e["t"].append(((pose[:, :3] - gt[:, :3]).norm(dim=-1) * 100).cpu())
            e["r"].append(torch.rad2deg(quat_angle(pose[:, 3:].double(), gt[:, 3:].double())).float().cpu())
            error = quat_to_matrix(gt[:, 3:].double()).transpose(-1, -2) @ quat_to_matrix(pose[:, 3:].double())
            e["axes"].append(torch.rad2deg(matrix_to_euler(error)).abs().float().cpu())
            e["open"].append((open_.cpu() == batch["open"]).float())
            e["coll"].append((collision.cpu() == batch["collision"]).float())
    policy.train(was_training)
    report = {"samples": len(dataset)}
    step = torch.cat(steps).numpy()
    for s, e in errs.items():
        t, r, axes = torch.cat(e["t"]).numpy(), torch.cat(e["r"]).numpy(), torch.cat(e["axes"]).numpy()
        by_decision = [
            {
                "decision": int(k),
                "samples": int((step == k).sum()),
                "trans_err_cm_median": float(np.median(t[step == k])),
                "rot_err_deg_mean": float(np.mean(r[step == k])),
                "rot_err_deg_median": float(np.median(r[step == k])),
            }
            for k in np.unique(step)
        ]
        report[s if s == "ensemble" else f"stage{s}"] = {
            "trans_err_cm_mean": float(np.mean(t)),
            "trans_err_cm_median": float(np.median(t)),
            "rot_err_deg_mean": float(np.mean(r)),
            "rot_err_deg_median": float(np.median(r)),
            "open_acc": float(torch.cat(e["open"]).mean()),
            "collision_acc": float(torch.cat(e["coll"]).mean()),
            "rot_err_axes_deg_median": [float(v) for v in np.median(axes, 0)],
            "rot_err_axes_deg_p90": [float(v) for v in np.percentile(axes, 90, 0)],
            "within_1cm_10deg": float(np.mean((t <= 1.0) & (r <= 10.0))),
            "within_3mm_2.5deg": float(np.mean((t <= 0.3) & (r <= 2.5))),
            "by_decision": by_decision,
        }
    return report


def format_report(report: dict) -> str:
    """Markdown table of an offline report."""
    keys = [
        "trans_err_cm_mean",
        "trans_err_cm_median",
        "rot_err_deg_mean",
        "open_acc",
        "collision_acc",
        "within_1cm_10deg",
    ]
    lines = ["| stage | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name in sorted(k for k in report if k.startswith("stage")) + [k for k in report if k == "ensemble"]:
        lines.append(f"| {name} | " + " | ".join(f"{report[name][k]:.3f}" for k in keys) + " |")
    lines.append(f"\n{report['samples']} keyframe samples")
    return "\n".join(lines)
