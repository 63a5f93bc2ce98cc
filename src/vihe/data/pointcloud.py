"""World-frame point clouds fused from calibrated RGB-D cameras and cropped to the workspace."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vihe.data.observation import Observation
from vihe.errors import EpisodeFormatError

DEFAULT_CAMERAS = ("front", "left_shoulder", "right_shoulder", "wrist")
"""Cameras fused by default, as PerAct and RVT."""

DEFAULT_BOUNDS = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)
"""RLBench scene bounds ``[x_min, y_min, z_min, x_max, y_max, z_max]`` (metres)."""


def points_inside_bounds(points: np.ndarray, bounds: Sequence[float]) -> np.ndarray:
    """Which points are finite and inside ``bounds`` (inclusive): the mask that selects them.
    ``(N, 3) -> (N,)`` bool."""
    lo, hi = np.asarray(bounds[:3]), np.asarray(bounds[3:])
    with np.errstate(invalid="ignore"):
        return np.isfinite(points).all(-1) & (points >= lo).all(-1) & (points <= hi).all(-1)


def fuse_point_cloud(
    observation: Observation,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    bounds: Sequence[float] | None = DEFAULT_BOUNDS,
) -> tuple[np.ndarray, np.ndarray]:
    """Fuse the chosen cameras into one world-frame cloud.

    Every pixel with finite depth becomes a point (PyRep's back-projection, see
    :meth:`PinholeCamera.depth_to_world`); points outside ``bounds`` are dropped (``None`` keeps
    all). Raises when a camera is missing or its depth has no finite value at all.

    Returns:
        points ``(N, 3)`` float32 metres and colours ``(N, 3)`` float32 in [0, 1], in camera
        order then row-major pixel order.
    """
    all_points, all_colors = [], []
    for name in cameras:
        if name not in observation.cameras:
            raise EpisodeFormatError(
                f"camera {name!r} is not in the observation (it has: {', '.join(observation.cameras) or 'none'})"
            )
        view = observation.cameras[name]
        if not np.isfinite(view.depth).any():
            raise EpisodeFormatError(f"camera {name!r}: the depth image has no finite value (all NaN/inf)")
        points = view.camera.depth_to_world(view.depth).reshape(-1, 3)
        colors = view.rgb.reshape(-1, 3)
        keep = points_inside_bounds(points, bounds) if bounds is not None else np.isfinite(points).all(-1)
        all_points.append(points[keep].astype(np.float32))
        all_colors.append(colors[keep].astype(np.float32) / 255.0)
    if not all_points:
        raise EpisodeFormatError("fuse_point_cloud: no cameras chosen")
    return np.concatenate(all_points), np.concatenate(all_colors)
