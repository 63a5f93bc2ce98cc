"""Which rotation axis a trained row gets wrong on the offline protocol: the mean absolute error of
each extrinsic xyz Euler angle (roll, pitch, yaw) per stage, on every sample start of the unseen
open_drawer episodes (``learning_protocol.py``'s ``all_frames``), and per test episode the mean
predicted and true yaw (a misread scene shows as one episode's yaw offset, a prior as the same
answer for both).

    .venv/bin/python -m experiments.rotation_refinement.rotation_axes outputs/refinement_rows/yaw15-seed0 ... \
        [--json experiments/rotation_refinement/results/rotation_axes.json]
"""

from __future__ import annotations

import argparse
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="trained run folders (their latest checkpoint)")
    parser.add_argument("--json", default=str(HERE / "results" / "rotation_axes.json"))
    args = parser.parse_args()

    import torch

    from benchmarks.learning_protocol import TEST, protocol_datasets
    from vihe.geometry.se3 import GIMBAL_SNAP_DEG, matrix_to_euler, pose_to_matrix
    from vihe.policies.vihe.policy import VIHEPolicy

    def euler_deg(poses):
        return torch.rad2deg(matrix_to_euler(pose_to_matrix(poses.double())[:, :3, :3], GIMBAL_SNAP_DEG))

    result = {"protocol": "offline open_drawer, test episodes 4-5, every sample start", "runs": {}}
    for run in args.runs:
        policy = VIHEPolicy.from_pretrained(run).eval()
        rows = {}
        for episode in TEST:
            _, every = protocol_datasets(policy.config, [episode])
            batch = every.batch(range(len(every)), random_instruction=False)
            inputs = [batch[k] for k in ("points", "colors", "valid", "proprio", "instruction")]
            stages = policy.act(*inputs, gripper_pose=batch["gripper_pose"])
            truth = euler_deg(batch["pose"])
            for stage in stages:
                error = (euler_deg(stage.pose) - truth + 180) % 360 - 180
                entry = rows.setdefault(f"stage{stage.stage}", {"abs_err": [], "yaw": {}})
                entry["abs_err"].append(error.abs())
                entry["yaw"][f"episode{episode}"] = {
                    "true_deg": float(truth[:, 2].mean()),
                    "predicted_deg": float(euler_deg(stage.pose)[:, 2].mean()),
                }
        for entry in rows.values():
            mean = torch.cat(entry.pop("abs_err")).mean(0)
            entry["mean_abs_err_deg"] = dict(zip(("roll", "pitch", "yaw"), map(float, mean), strict=True))
        result["runs"][run] = rows
        last = rows[f"stage{len(rows) - 1}"]
        print(run, {k: round(v, 1) for k, v in last["mean_abs_err_deg"].items()}, last["yaw"])
    write_json(args.json, result)


if __name__ == "__main__":
    main()
