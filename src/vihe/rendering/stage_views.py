"""One stage's five views of a point cloud, written as a titled contact sheet (and an npz).

What ``vihe render`` and the offline quickstart draw: the workspace rig at stage 0, the
in-hand rig at a given gripper pose at stages 1-2.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vihe.io import atomic_open
from vihe.rendering.contact_sheet import render_sheet
from vihe.rendering.rasterizer import CHANNELS, rasterize
from vihe.rendering.rigs import RigConfig, Workspace, stage_rig


@dataclass
class StageViews:
    """What was written: the sheet, the npz (or None), and the render's shapes."""

    sheet: Path
    npz: Path | None
    views: int
    image_size: int
    points: int
    images_shape: tuple
    mask_shape: tuple


def write_stage_views(
    points: np.ndarray,
    colors: np.ndarray,
    workspace: Workspace,
    rig: RigConfig,
    stage: int,
    pose: np.ndarray | None,
    title: str,
    out: str | Path,
    npz: str | Path | None = None,
    device: str = "cpu",
) -> StageViews:
    """Render ``points (N, 3)`` / ``colors (N, 3)`` through stage ``stage``'s rig (the in-hand
    one at ``pose``, xyz + xyzw, for stages 1-2) and write the sheet ``out`` (PNG) and, with
    ``npz``, images ``(5, 7, H, W)`` float32, mask ``(5, H, W)`` and the camera parameters.
    Both files are written atomically."""
    dev = torch.device(device)
    pose_t = None if pose is None else torch.tensor(np.asarray(pose)[None], dtype=torch.float32)
    cameras = stage_rig(workspace, rig, stage, pose_t, 1, dev)
    render = rasterize(
        torch.from_numpy(points)[None].to(dev),
        torch.from_numpy(colors)[None].to(dev),
        cameras,
        splat_radius=rig.splat_radius,
    )
    images = render.images[0].cpu().numpy().astype(np.float32)
    mask = render.mask[0].cpu().numpy()
    sheet = render_sheet(images, mask, list(cameras.names), f"{title} - {len(points)} points")
    with atomic_open(out) as handle:
        sheet.save(handle, format="PNG")
    if npz:
        params = {
            k: v[0] if v.ndim and k not in ("image_size", "view_names") else v for k, v in cameras.as_dict().items()
        }
        buffer = io.BytesIO()
        np.savez_compressed(
            buffer,
            images=images,
            mask=mask,
            channels=np.asarray(CHANNELS),
            stage=np.asarray(stage),
            pose=np.asarray(pose if pose is not None else np.full(7, np.nan), np.float64),
            **params,
        )
        with atomic_open(npz) as handle:
            handle.write(buffer.getvalue())
    return StageViews(
        Path(out), Path(npz) if npz else None, len(cameras.names), rig.image_size, len(points), images.shape, mask.shape
    )


def describe(result: StageViews) -> list[str]:
    """The lines a command prints about what it wrote."""
    lines = [
        f"wrote {result.sheet} ({result.views} views, {result.image_size}x{result.image_size}, {result.points} points)"
    ]
    if result.npz:
        lines.append(f"wrote {result.npz} (images {result.images_shape} float32, mask {result.mask_shape} bool)")
    return lines
