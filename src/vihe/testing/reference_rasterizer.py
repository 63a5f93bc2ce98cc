"""An obviously-correct, slow reference rasterizer: a Python loop over points, float64.

The tests check the vectorised one against it, and ``benchmarks/render.py`` reports their agreement.
"""

from __future__ import annotations

import numpy as np


def reference_rasterize(points, colors, T_world_cam, half_extent, near, far, image_size, splat_radius):
    """Render one scene into one view.

    Args: points ``(N, 3)``, colors ``(N, 3)``, ``T_world_cam (4, 4)``, floats, ints.
    Returns: images ``(7, S, S)``, mask ``(S, S)``, point index ``(S, S)`` (-1 empty).
    """
    points = np.asarray(points, np.float64)
    S, r = int(image_size), int(splat_radius)
    T = np.linalg.inv(np.asarray(T_world_cam, np.float64))
    zbuf = np.full((S, S), np.inf)
    index = np.full((S, S), -1, dtype=np.int64)
    for n, p in enumerate(points):
        x, y, z = T[:3, :3] @ p + T[:3, 3]
        if not (near <= z <= far):
            continue
        col = int(np.floor((x + half_extent) * S / (2 * half_extent)))
        row = int(np.floor((y + half_extent) * S / (2 * half_extent)))
        if not (0 <= col < S and 0 <= row < S):
            continue
        r0, r1, c0, c1 = max(row - r, 0), min(row + r + 1, S), max(col - r, 0), min(col + r + 1, S)
        window = zbuf[r0:r1, c0:c1]
        closer = z < window  # strict: on a tie the earlier point keeps the pixel
        window[closer] = z
        index[r0:r1, c0:c1][closer] = n
    mask = index >= 0
    images = np.zeros((7, S, S))
    images[0:3, mask] = np.asarray(colors, np.float64)[index[mask]].T
    images[3, mask] = zbuf[mask]
    images[4:7, mask] = points[index[mask]].T
    return images, mask, index
