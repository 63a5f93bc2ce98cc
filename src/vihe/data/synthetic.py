"""A procedural tabletop point cloud: the embedded default scene when no episodes are at hand."""

from __future__ import annotations

import numpy as np


def _box_surface(rng, lo, hi, n):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    area = np.array([(hi - lo)[[1, 2]].prod(), (hi - lo)[[0, 2]].prod(), (hi - lo)[[0, 1]].prod()])
    axis = rng.choice(3, size=n, p=np.repeat(area, 1) / area.sum())
    pts = lo + rng.random((n, 3)) * (hi - lo)
    side = rng.random(n) < 0.5
    pts[np.arange(n), axis] = np.where(side, lo[axis], hi[axis])
    return pts


def tabletop_scene(seed: int = 0, n_points: int = 65536) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A table with three boxes in RLBench's workspace.

    Returns:
        points ``(N, 3)`` float32 metres, colours ``(N, 3)`` float32 in [0, 1], and a gripper pose
        ``(7,)`` (xyz + quaternion xyzw, pointing down) just above the red box.
    """
    rng = np.random.default_rng(seed)
    n_table = n_points // 2
    table = np.column_stack((rng.uniform(-0.3, 0.7, n_table), rng.uniform(-0.5, 0.5, n_table), np.full(n_table, 0.752)))
    parts, colors = [table], [np.tile([0.62, 0.47, 0.32], (n_table, 1)) + rng.normal(0, 0.03, (n_table, 3))]
    boxes = [
        ((0.15, -0.15, 0.752), (0.25, -0.05, 0.85), (0.85, 0.15, 0.15)),
        ((0.30, 0.10, 0.752), (0.42, 0.22, 0.80), (0.15, 0.35, 0.85)),
        ((-0.05, 0.20, 0.752), (0.03, 0.28, 0.95), (0.20, 0.70, 0.25)),
    ]
    per_box = (n_points - n_table) // len(boxes)
    for i, (lo, hi, rgb) in enumerate(boxes):
        n = per_box if i < len(boxes) - 1 else n_points - n_table - per_box * (len(boxes) - 1)
        parts.append(_box_surface(rng, lo, hi, n))
        colors.append(np.tile(rgb, (n, 1)) + rng.normal(0, 0.02, (n, 3)))
    pose = np.array([0.20, -0.10, 0.95, 0.0, 1.0, 0.0, 0.0])  # fingers pointing down (-z)
    return (
        np.concatenate(parts).astype(np.float32),
        np.clip(np.concatenate(colors), 0, 1).astype(np.float32),
        pose,
    )
