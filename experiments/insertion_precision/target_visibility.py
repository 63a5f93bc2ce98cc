"""How much of the object under a decision's target each stage's views show: is the object there
to be read, or hidden behind the arm or too small?

    .venv/bin/python -m experiments.insertion_precision.target_visibility \\
        --data outputs/recipe-dr/demos/PlugCharger-v1 outputs/recipe-dr/demos/PegInsertionSide-v1 \\
        --image-sizes 48 96 --json experiments/insertion_precision/results/target_visibility_training_demos.json

The object is taken from the cloud by geometry: the points within ``--radius`` (horizontally) of
the decision's target position, above the table (``--table-z`` + 5 mm) and more than 1 cm below the
target (below the fingers of a top-down grasp). Per stage (in-hand rigs at the demonstrated target,
as training places them before perturbing), image size and view: the pixels those points win in
the full render (``shown``), the pixels they fill rendered alone (``alone``: what the view's
resolution allows), ``visible`` = shown / alone per scene (0: hidden behind other points), and
what won the pixels lost: the table, something above the object (the gripper, the arm) or other.
The in-hand rigs at the truth cut away what lies beyond their boxes by construction; where the
policy's own stage 0 puts them is another question (its answers are in decision_yaw.py's files).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import require_folders, write_json
from experiments.insertion_precision.decision_yaw import decision_samples
from vihe.policies.factory import make_policy
from vihe.rendering.rasterizer import rasterize
from vihe.rendering.rigs import RigConfig, Workspace, stage_rig

Tensor = torch.Tensor


def object_mask(points: Tensor, valid: Tensor, target: Tensor, radius: float, table_z: float) -> Tensor:
    """``points (B, N, 3)``, ``valid (B, N)``, ``target (B, 3)`` -> ``(B, N)`` bool: the points within
    ``radius`` (in x, y) of the target, above ``table_z`` + 5 mm and more than 1 cm below the target."""
    near = (points[..., :2] - target[:, None, :2]).norm(dim=-1) <= radius
    z = points[..., 2]
    return valid & near & (z > table_z + 0.005) & (z < target[:, None, 2] - 0.01)


def object_pixels(
    points: Tensor, colors: Tensor, valid: Tensor, chosen: Tensor, rig: RigConfig, workspace: Workspace, stage: int,
    pose: Tensor, table_z: float,
) -> dict[str, Tensor]:  # fmt: skip
    """Per scene and view ``(B, V)`` pixel counts: ``shown``, the pixels the ``chosen (B, N)`` points
    win in the render of every valid point; ``alone``, the pixels they fill rendered without the
    others; and of the pixels lost (filled alone, not shown) what won them: ``lost_to_table`` (a
    point at most 5 mm above ``table_z``), ``lost_to_above`` (a point higher than 1 cm below the
    target ``pose[:, 2]``: the gripper, the arm) and ``lost_to_other`` (anything between, e.g. other
    objects). The in-hand rigs stand at ``pose (B, 7)``."""
    cameras = stage_rig(workspace, rig, stage, pose if stage > 0 else None, points.shape[0], points.device)
    full = rasterize(points, colors, cameras, valid=valid, splat_radius=rig.splat_radius)
    index = full.point_index.clamp(min=0).flatten(1)  # (B, V * H * W) into the scene's N points
    won = torch.gather(chosen, 1, index).view_as(full.mask) & full.mask
    alone = rasterize(points, colors, cameras, valid=chosen, splat_radius=rig.splat_radius).mask
    lost = alone & ~won & full.mask
    winner_z = torch.gather(points[..., 2], 1, index).view_as(full.mask)
    on_table = winner_z <= table_z + 0.005
    above = winner_z >= pose[:, 2, None, None, None] - 0.01
    count = lambda m: m.flatten(2).sum(-1)
    return {
        "shown": count(won),
        "alone": count(alone),
        "lost_to_table": count(lost & on_table),
        "lost_to_above": count(lost & above & ~on_table),
        "lost_to_other": count(lost & ~above & ~on_table),
    }


def summarise(counts: dict[str, np.ndarray], names: list[str]) -> dict:
    """Pixel counts ``(S, V)`` per kind (:func:`object_pixels`) -> per view and for the views
    together: the median of each count over the scenes, the median of the scenes' visible fractions
    (shown / alone, scenes whose object fills no pixel alone left out) and the scenes where it is
    hidden (fills pixels alone, shows none)."""

    def one(c: dict[str, np.ndarray]) -> dict:
        seen = c["alone"] > 0
        fraction = c["shown"][seen] / c["alone"][seen]
        out = {f"{kind}_pixels_median": float(np.median(v)) for kind, v in c.items()}
        out["visible_median"] = float(np.median(fraction)) if seen.any() else None
        out["hidden_scenes"] = int(((c["shown"] == 0) & seen).sum())
        return out

    out = {name: one({k: v[:, i] for k, v in counts.items()}) for i, name in enumerate(names)}
    out["all_views"] = one({k: v.sum(1) for k, v in counts.items()})
    return out


def target_visibility(config, folder: str, decision: int, image_sizes: list[int], cache: str, radius: float,
                      table_z: float, batch_size: int = 4) -> dict:  # fmt: skip
    dataset, chosen = decision_samples(config, folder, decision, cache)
    workspace = Workspace(tuple(config.workspace))
    if not chosen:  # bad input, as for a missing folder: exit code 2
        print(f"{folder}: no sample of decision {decision}", file=sys.stderr)
        raise SystemExit(2)
    counts: dict[tuple[int, int], list[dict[str, Tensor]]] = {}
    object_points = []
    names = None
    for start in range(0, len(chosen), batch_size):
        batch = dataset.batch(chosen[start : start + batch_size], random_instruction=False)
        points, colors, valid, pose = batch["points"], batch["colors"], batch["valid"], batch["pose"]
        mask = object_mask(points, valid, pose[:, :3], radius, table_z)
        object_points.append(mask.sum(1))
        for size in image_sizes:
            rig = dataclasses.replace(config.rig, image_size=size)
            for stage in range(config.num_stages):
                counts.setdefault((size, stage), []).append(
                    object_pixels(points, colors, valid, mask, rig, workspace, stage, pose, table_z)
                )
                if names is None:
                    names = list(stage_rig(workspace, rig, 0, None, 1).names)
    result = {"samples": len(chosen), "object_points_median": float(torch.cat(object_points).median())}
    for (size, stage), parts in counts.items():
        joined = {kind: torch.cat([p[kind] for p in parts]).numpy() for kind in parts[0]}
        result.setdefault(f"image_size_{size}", {})[f"stage{stage}"] = summarise(joined, names)
    return result


def shown_alone(counts: dict) -> str:
    return f"{counts['shown_pixels_median']:.0f}/{counts['alone_pixels_median']:.0f}"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", nargs="+", required=True, help="task folders of demonstrations")
    parser.add_argument("--policy", default="pretrained", help="whose rig, workspace and cameras (its weights unused)")
    parser.add_argument("--image-sizes", nargs="+", type=int, default=[48, 96])
    parser.add_argument("--decision", type=int, default=0, help="which keyframe decision (0: the first)")
    parser.add_argument("--radius", type=float, default=0.035, help="metres, horizontally from the target")
    parser.add_argument("--table-z", type=float, default=0.0, help="the table's height, metres")
    parser.add_argument("--json", required=True)
    args = parser.parse_args(argv)
    require_folders(args.data, distinct_names=True)
    config = make_policy(args.policy).config
    report = {}
    with tempfile.TemporaryDirectory() as cache:
        for folder in args.data:
            result = target_visibility(
                config, folder, args.decision, args.image_sizes, cache, args.radius, args.table_z
            )
            report[Path(folder).name] = result
            for size in args.image_sizes:
                line = ", ".join(
                    f"{stage} {shown_alone(v['all_views'])} px (top {shown_alone(v['top'])})"
                    for stage, v in result[f"image_size_{size}"].items()
                )
                print(f"{Path(folder).name} at {size} px ({result['samples']} samples): shown/alone {line}", flush=True)
    settings = {"decision": args.decision, "radius": args.radius, "table_z": args.table_z, "policy": args.policy}
    write_json(args.json, {"data": args.data, **settings, "tasks": report})


if __name__ == "__main__":
    main()
