"""One picture per ``vihe sim eval --perturb`` factor: a sensor camera's first frame of an
episode unperturbed beside the same episode perturbed (depth for ``depth_noise``).

    .venv/bin/python -m benchmarks.perturbation_pictures [--task PickCube-v1] [--seed 0] [--out docs/perturbations.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def depth_image(depth: np.ndarray) -> np.ndarray:
    """Depth (metres, NaN where no reading) as grey RGB, near bright: ``(H, W) -> (H, W, 3)`` uint8."""
    valid = np.isfinite(depth)
    lo, hi = (np.nanmin(depth), np.nanmax(depth)) if valid.any() else (0.0, 1.0)
    grey = np.where(valid, 1.0 - (depth - lo) / max(hi - lo, 1e-6), 0.0)
    return (np.clip(grey, 0, 1)[..., None].repeat(3, -1) * 255).astype(np.uint8)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="PickCube-v1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--camera", default="front")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "perturbations.png")
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vihe.errors import ConfigError
    from vihe.sim.maniskill_env import ManiSkillEnv
    from vihe.sim.perturb import FACTORS, parse_perturbations

    env = ManiSkillEnv(args.task, image_size=160)
    factors = []
    for factor in FACTORS:
        try:
            env.check_perturbations(args.task, parse_perturbations(factor))
            factors.append(factor)
        except ConfigError as error:  # not a factor this task takes (e.g. no receiver)
            print(f"skipped: {error}")
    env.set_perturbations(())
    env.reset(args.seed)
    plain = env.observe().cameras[args.camera]
    fig, axes = plt.subplots(len(factors), 2, figsize=(4.4, 2.3 * len(factors)))
    for row, factor in zip(axes, factors, strict=True):
        env.set_perturbations(parse_perturbations(factor))
        env.reset(args.seed)
        seen = env.observe().cameras[args.camera]
        as_image = depth_image if factor == "depth_noise" else (lambda c: c)
        pair = (plain.depth, seen.depth) if factor == "depth_noise" else (plain.rgb, seen.rgb)
        for axis, image, title in zip(row, pair, ("unperturbed", factor), strict=True):
            axis.imshow(as_image(image))
            axis.set_title(title, fontsize=9)
            axis.axis("off")
    env.close()
    fig.suptitle(f"{args.task}, seed {args.seed}, the {args.camera} camera", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.985))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=70)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
