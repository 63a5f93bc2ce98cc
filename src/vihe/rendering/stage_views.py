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


def render_episode_frame(
    episode,
    frame: int,
    stage: int,
    rig: RigConfig,
    out: str | Path,
    npz: str | Path | None = None,
    pose=None,
    bounds=None,
    cameras=None,
    keyframe_thresholds: tuple[float, int] = (0.1, 4),
    device: str = "cpu",
) -> tuple[StageViews, list[str]]:
    """What ``vihe render`` does: stage ``stage``'s views of ``frame`` of ``episode``, written as
    :func:`write_stage_views` does. The workspace and cameras are ``bounds`` / ``cameras`` when
    given, else the ones the episode declares (a simulator recording), else RLBench's. The in-hand
    stages' rig sits at ``pose`` (xyz + xyzw) or, by default, at the next keyframe's gripper pose
    (keyframes found with ``keyframe_thresholds`` where the format finds them).
    ``-> (what was written, notes for the user)``."""
    from vihe.data.episodes import episode_keyframes
    from vihe.data.pointcloud import DEFAULT_BOUNDS, DEFAULT_CAMERAS, fuse_point_cloud
    from vihe.data.samples import decision_step
    from vihe.errors import VIHEError

    if not 0 <= frame < episode.num_frames:
        raise VIHEError(f"frame {frame}: {episode.path} has frames 0..{episode.num_frames - 1}", param="frame")
    declared = episode.settings
    notes = []
    used = [k for k, given in (("workspace", bounds), ("data.cameras", cameras)) if k in declared and not given]
    if used:
        notes.append(f"settings the episode declares (given bounds / cameras win): {', '.join(used)}")
    bounds = bounds or declared.get("workspace") or list(DEFAULT_BOUNDS)
    cameras = cameras or declared.get("data.cameras") or list(DEFAULT_CAMERAS)
    if stage > 0:
        if pose is not None:
            pose = np.asarray(pose, dtype=np.float64)
            if pose.shape != (7,) or not np.isfinite(pose).all() or np.linalg.norm(pose[3:]) < 1e-6:
                raise VIHEError(
                    f"pose {' '.join(map(str, pose.ravel()))}: expected finite X Y Z and a non-zero quaternion "
                    "QX QY QZ QW",
                    param="pose",
                )
            pose[3:] /= np.linalg.norm(pose[3:])
            pose_source = "the given pose"
        else:
            keyframes = episode_keyframes(episode, *keyframe_thresholds)
            _, target = decision_step(keyframes, frame)
            target = keyframes[-1] if target is None else target  # after the last: the last one
            pose = episode.states[target].gripper_pose
            pose_source = f"keyframe {target}"
    elif pose is not None:
        raise VIHEError("pose: only used by the in-hand stages (1 or 2), which are placed at a pose", param="pose")
    workspace = Workspace(tuple(bounds))
    observation = episode.observation(frame, tuple(cameras))
    points, colors = fuse_point_cloud(observation, cameras, workspace.bounds)
    title = f"{episode.path.name} frame {frame} stage {stage}"
    if pose is not None:
        title += f" at {pose_source} ({', '.join(f'{x:.3f}' for x in pose[:3])})"
    written = write_stage_views(points, colors, workspace, rig, stage, pose, title, out, npz, device)
    return written, notes


def describe(result: StageViews) -> list[str]:
    """The lines a command prints about what it wrote."""
    lines = [
        f"wrote {result.sheet} ({result.views} views, {result.image_size}x{result.image_size}, {result.points} points)"
    ]
    if result.npz:
        lines.append(f"wrote {result.npz} (images {result.images_shape} float32, mask {result.mask_shape} bool)")
    return lines
