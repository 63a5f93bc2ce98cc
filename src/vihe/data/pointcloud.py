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


MEDIAN_ROWS = 128
"""Rows :func:`median_depth` filters at a time: a window's copies of a large image stay small."""


def median_depth(depth: np.ndarray, size: int) -> np.ndarray:
    """``depth (H, W)`` with each valid pixel replaced by the lower median of the valid pixels of
    the ``size x size`` window around it (``size`` odd; NaN or inf: no reading, left as it is and
    ignored by its neighbours). Noise on a minority of the pixels around a pixel no longer moves
    it, and a depth edge stays where the window's majority puts it: the lower median is always one
    of the window's own depths, never the mean of two sides of an edge."""
    if size % 2 != 1 or size < 1:
        raise ValueError(f"median_depth: size must be odd and >= 1, got {size}")
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth)
    out = depth.copy()
    if size == 1:
        return out
    r = size // 2
    padded = np.pad(np.where(valid, depth, np.nan), r, mode="constant", constant_values=np.nan)
    for top in range(0, depth.shape[0], MEDIAN_ROWS):
        rows = slice(top, min(top + MEDIAN_ROWS, depth.shape[0]))
        band = padded[rows.start : rows.stop + 2 * r]
        windows = np.lib.stride_tricks.sliding_window_view(band, (size, size))
        here = valid[rows]
        values = np.sort(windows[here].reshape(-1, size * size), axis=-1)  # NaN sort last
        count = np.isfinite(values).sum(-1)  # >= 1: the centre itself
        out[rows][here] = values[np.arange(len(values)), (count - 1) // 2]
    return out


def fuse_point_cloud(
    observation: Observation,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    bounds: Sequence[float] | None = DEFAULT_BOUNDS,
    depth_median: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Fuse the chosen cameras into one world-frame cloud.

    Every pixel with finite depth becomes a point (PyRep's back-projection, see
    :meth:`PinholeCamera.depth_to_world`); points outside ``bounds`` are dropped (``None`` keeps
    all). ``depth_median`` > 1: each depth image first goes through :func:`median_depth` of that
    window. Raises when a camera is missing or its depth has no finite value at all.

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
        depth = median_depth(view.depth, depth_median) if depth_median > 1 else view.depth
        points = view.camera.depth_to_world(depth).reshape(-1, 3)
        colors = view.rgb.reshape(-1, 3)
        keep = points_inside_bounds(points, bounds) if bounds is not None else np.isfinite(points).all(-1)
        all_points.append(points[keep].astype(np.float32))
        all_colors.append(colors[keep].astype(np.float32) / 255.0)
    if not all_points:
        raise EpisodeFormatError("fuse_point_cloud: no cameras chosen")
    return np.concatenate(all_points), np.concatenate(all_colors)


NEIGHBOURHOOD = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
"""The 27 voxel offsets of a voxel's 3 x 3 x 3 neighbourhood (itself included)."""


def dense_points(points: np.ndarray, voxel: float, min_points: int) -> np.ndarray:
    """Which points have at least ``min_points`` points (themselves included) in the 3 x 3 x 3
    voxels of side ``voxel`` around their own: the mask that drops isolated points, such as depth
    noise flung off a surface, and keeps surfaces (a surface seen at a few millimetres' spacing
    fills its neighbourhood many times over). ``(N, 3)`` finite points ``-> (N,)`` bool; exact (no
    hashing: the voxel grid's size is checked to fit the 64-bit keys)."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    points = np.asarray(points, dtype=np.float64)
    if not (np.isfinite(voxel) and voxel > 0) or not np.isfinite(points).all():
        raise ValueError("dense_points: expected finite points and a finite voxel > 0")
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(0) - 1  # every neighbour index >= 0
    dims = cells.max(0) + 2
    if int(dims[0]) * int(dims[1]) * int(dims[2]) >= 2**62:
        raise ValueError(f"dense_points: {voxel} m voxels over this cloud's extent overflow the voxel keys")
    flat = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    occupied, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    total = np.zeros(len(occupied), dtype=np.int64)  # per occupied voxel, the points around it
    for dx, dy, dz in NEIGHBOURHOOD:
        neighbour = occupied + (dx * dims[1] + dy) * dims[2] + dz
        at = np.minimum(np.searchsorted(occupied, neighbour), len(occupied) - 1)
        total += np.where(occupied[at] == neighbour, counts[at], 0)
    return total[inverse.reshape(-1)] >= min_points


def drop_outliers(
    points: np.ndarray, colors: np.ndarray, voxel: float, min_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """``points (N, 3)`` and their ``colors`` without the points :func:`dense_points` finds
    isolated; as they are when ``voxel`` is 0 (off)."""
    if voxel <= 0:
        return points, colors
    keep = dense_points(points, voxel, min_points)
    return points[keep], colors[keep]
