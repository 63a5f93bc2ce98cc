"""Offline evaluation: predicted keyframe actions against the recorded ones, per stage.

Every keyframe sample (frame 0 and every keyframe but the last, to the next keyframe) is run
through the acting path (each in-hand rig at the previous stage's prediction). Per stage ``s``:
translation error (cm, mean and median), rotation error (degrees, geodesic), gripper-open and
collision accuracy, and the fraction of samples within 1 cm and 10 degrees.
"""

from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from vihe.data.samples import SampleDataset
from vihe.geometry.se3 import quat_angle


@torch.no_grad()
def evaluate_offline(
    policy, dataset: SampleDataset, batch_size: int = 4, num_stages: int | None = None, progress: bool = True
) -> dict:
    """``-> {"samples": n, "stage0": {...}, "stage1": {...}, ...}`` (one entry per stage run)."""
    was_training = policy.training
    policy.eval()
    n_stages = num_stages or policy.config.num_stages
    device = policy.device
    errs = {s: {"t": [], "r": [], "open": [], "coll": []} for s in range(n_stages)}
    order = range(0, len(dataset), batch_size)
    for start in tqdm(order, desc="offline eval", unit="batch", disable=not progress, leave=False):
        batch = dataset.batch(range(start, min(len(dataset), start + batch_size)), random_instruction=False)
        results = policy.act(
            batch["points"].to(device),
            batch["colors"].to(device),
            batch["valid"].to(device),
            batch["proprio"].to(device),
            batch["instruction"],
            num_stages=n_stages,
            gripper_pose=batch["gripper_pose"].to(device),
        )
        gt = batch["pose"].to(device)
        for r in results:
            e = errs[r.stage]
            e["t"].append(((r.pose[:, :3] - gt[:, :3]).norm(dim=-1) * 100).cpu())
            e["r"].append(torch.rad2deg(quat_angle(r.pose[:, 3:].double(), gt[:, 3:].double())).float().cpu())
            e["open"].append((r.logits["open"].argmax(-1).cpu() == batch["open"]).float())
            e["coll"].append((r.logits["collision"].argmax(-1).cpu() == batch["collision"]).float())
    policy.train(was_training)
    report = {"samples": len(dataset)}
    for s, e in errs.items():
        t, r = torch.cat(e["t"]).numpy(), torch.cat(e["r"]).numpy()
        report[f"stage{s}"] = {
            "trans_err_cm_mean": float(np.mean(t)),
            "trans_err_cm_median": float(np.median(t)),
            "rot_err_deg_mean": float(np.mean(r)),
            "rot_err_deg_median": float(np.median(r)),
            "open_acc": float(torch.cat(e["open"]).mean()),
            "collision_acc": float(torch.cat(e["coll"]).mean()),
            "within_1cm_10deg": float(np.mean((t <= 1.0) & (r <= 10.0))),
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
    for name in sorted(k for k in report if k.startswith("stage")):
        lines.append(f"| {name} | " + " | ".join(f"{report[name][k]:.3f}" for k in keys) + " |")
    lines.append(f"\n{report['samples']} keyframe samples")
    return "\n".join(lines)
