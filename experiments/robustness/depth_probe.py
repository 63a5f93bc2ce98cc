"""How much of a noisy cloud each denoiser leaves off the true surfaces, and what it costs a clean one.

For training seeds of PickCube and StackCube (not the study's), fuses the shipped VIHE's cameras
clean and under ``depth_noise`` at each level, then per denoiser (the median window of
``data.depth_median`` and the 3D filter of ``data.outlier_voxel`` / ``outlier_min_points``) reports
the points kept (per clean point) and the fraction more than 2 cm from the clean cloud (flying
points the renderer would paint in front of the surfaces); on the clean cloud, the fraction moved
more than 5 mm. Writes ``results/depth_probe.json``.

    .venv/bin/python -m experiments.robustness.depth_probe
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
DENOISERS = {"none": (0, 0.0), "median 3": (3, 0.0), "median 5": (5, 0.0), "outliers": (0, 0.01),
             "median 3 + outliers": (3, 0.01), "median 5 + outliers": (5, 0.01)}  # fmt: skip
"""``(depth_median, outlier_voxel)``; ``outlier_min_points`` 8 throughout."""
LEVELS = ("depth_noise:light", "depth_noise:mid", "depth_noise:heavy")
TASKS, SEEDS = ("PickCube-v1", "StackCube-v1"), (0, 1)


def main() -> None:
    from scipy.spatial import cKDTree

    from benchmarks.common import write_json
    from vihe.data.pointcloud import drop_outliers, fuse_point_cloud
    from vihe.policies.factory import make_policy
    from vihe.sim.maniskill_env import ManiSkillEnv
    from vihe.sim.perturb import parse_perturbations

    cfg = make_policy("pretrained").config
    cams, ws = cfg.data.cameras, cfg.workspace
    rows = []
    for task in TASKS:
        env = ManiSkillEnv(task, image_size=128)
        for seed in SEEDS:
            env.set_perturbations(())
            env.reset(seed)
            clean_obs = env.observe()
            clean, _ = fuse_point_cloud(clean_obs, cams, ws)
            tree = cKDTree(clean)
            for level in ("clean", *LEVELS):
                if level != "clean":
                    env.set_perturbations(parse_perturbations(level))
                    env.reset(seed)
                obs = clean_obs if level == "clean" else env.observe()
                for name, (median, voxel) in DENOISERS.items():
                    points, colors = fuse_point_cloud(obs, cams, ws, median)
                    points, _ = drop_outliers(points, colors, voxel, 8)
                    distance, _ = tree.query(points)
                    rows.append(
                        {
                            "task": task,
                            "seed": seed,
                            "level": level,
                            "denoiser": name,
                            "kept": round(len(points) / len(clean), 4),
                            "off_2cm": round(float((distance > 0.02).mean()), 4),
                            "off_5mm": round(float((distance > 0.005).mean()), 4),
                        }
                    )
        env.close()
    summary = {}
    for level in ("clean", *LEVELS):
        for name in DENOISERS:
            picked = [r for r in rows if r["level"] == level and r["denoiser"] == name]
            summary.setdefault(level, {})[name] = {
                k: round(float(np.mean([r[k] for r in picked])), 4) for k in ("kept", "off_2cm", "off_5mm")
            }
    write_json(RESULTS / "depth_probe.json", {"tasks": TASKS, "seeds": SEEDS, "summary": summary, "rows": rows})
    print("| level | " + " | ".join(DENOISERS) + " |")
    print("|---|" + "---|" * len(DENOISERS))
    for level, by in summary.items():
        key = "off_5mm" if level == "clean" else "off_2cm"
        print(f"| {level} ({key}) | " + " | ".join(f"{v[key]:.3f} (kept {v['kept']:.2f})" for v in by.values()) + " |")


if __name__ == "__main__":
    main()
