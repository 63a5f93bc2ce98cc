"""Synthetic scenes whose only difficulty is orientation: one asymmetric object on a table.

Each scene is a fused point cloud (world frame, metres, the ManiSkill workspace and table frame)
of a table patch and one object (a peg with a capped, coloured head; a plug with two prongs; a
box with six coloured faces; or, drawn only when asked for, PlugCharger's charger) at a random
pose: yaw uniform over ``yaw_deg`` (PegInsertionSide and PlugCharger draw their objects' yaw over
+-60 degrees), roll and pitch uniform over ``tilt_deg`` (a peg a little turned in the hand).
The target gripper pose is a fixed grasp in the object's frame (fingers down onto its top,
closing across it), so its rotation is a function of the object's,
as a grasp's or an insertion's is. Only faces a camera above the table could see are sampled
(not the bottoms), with 1 mm of depth noise, as a fused RGB-D cloud would have them.

Everything is drawn from a ``torch.Generator``: scene ``i`` of a seed is the same on every machine.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from vihe.geometry.se3 import euler_to_matrix, make_transform, matrix_to_pose

Tensor = torch.Tensor

WORKSPACE = (-0.45, -0.5, -0.05, 0.55, 0.5, 0.95)
"""ManiSkill's workspace cube (:data:`vihe.sim.maniskill.WORKSPACE`), table top at z = 0."""

# Boxes of each object in its own frame: (centre xyz, half extents xyz, colour rgb). Per-face
# colours (the box) are given as a list of six colours (+x, -x, +y, -y, +z, -z).
_OBJECTS: dict[str, list[tuple]] = {
    "peg": [
        ((-0.03, 0.0, 0.0), (0.03, 0.015, 0.015), (0.25, 0.45, 0.9)),
        ((0.03, 0.0, 0.0), (0.03, 0.015, 0.015), (0.9, 0.35, 0.2)),
        ((0.068, 0.0, 0.0), (0.008, 0.022, 0.022), (0.95, 0.85, 0.2)),
    ],
    "plug": [
        ((0.0, 0.0, 0.0), (0.025, 0.03, 0.02), (0.3, 0.3, 0.32)),
        ((0.035, 0.014, 0.0), (0.01, 0.005, 0.006), (0.9, 0.9, 0.85)),
        ((0.035, -0.014, 0.0), (0.01, 0.005, 0.006), (0.9, 0.9, 0.85)),
    ],
    "box": [
        (
            (0.0, 0.0, 0.0),
            (0.05, 0.03, 0.02),
            [(0.9, 0.2, 0.2), (0.2, 0.8, 0.3), (0.2, 0.3, 0.9), (0.9, 0.8, 0.2), (0.8, 0.3, 0.8), (0.3, 0.8, 0.8)],
        )
    ],
    # ManiSkill's PlugCharger charger (its _base_size, _peg_size, _peg_gap): a 4 x 3 x 2.4 cm base
    # behind two 1.6 cm prongs 1.5 mm thick, all white (the prongs metallic, greyer in a render).
    "charger": [
        ((-0.02, 0.0, 0.0), (0.02, 0.015, 0.012), (0.9, 0.9, 0.9)),
        ((0.008, 0.007, 0.0), (0.008, 0.00075, 0.0032), (0.75, 0.75, 0.78)),
        ((0.008, -0.007, 0.0), (0.008, 0.00075, 0.0032), (0.75, 0.75, 0.78)),
    ],
}
OBJECT_KINDS = ("peg", "plug", "box")
"""The kinds drawn by default (the charger only when asked for, so earlier rows keep their scenes)."""
ALL_KINDS = tuple(_OBJECTS)

# The grasp in the object's frame: turned 180 degrees about x (the fingers' z down onto the top),
# at the top face a little behind the centre (behind the peg's head, the plug's prongs).
_GRASP_R = torch.diag(torch.tensor([1.0, -1.0, -1.0]))


@dataclass(frozen=True)
class SceneSpec:
    """The distribution scenes are drawn from.

    Attributes:
        kinds: the objects drawn (uniformly).
        yaw_deg: the object's yaw is uniform in ``[-yaw_deg, yaw_deg]``.
        tilt_deg: its roll and pitch are uniform in ``[-tilt_deg, tilt_deg]``.
        table_points, object_points_per_cm2: cloud density (the table patch is 0.6 m square).
        depth_noise: std of the Gaussian noise added to every point, metres.
    """

    kinds: tuple[str, ...] = OBJECT_KINDS
    yaw_deg: float = 60.0
    tilt_deg: float = 10.0
    table_points: int = 12000
    object_points_per_cm2: float = 6.0
    depth_noise: float = 0.001


def box_surface(center, half, colors, n_per_cm2: float, generator) -> tuple[Tensor, Tensor, Tensor]:
    """Points on the six faces of a box, by area: ``(N, 3)`` points, ``(N, 3)`` colours, ``(N, 3)`` normals."""
    center, half = torch.tensor(center), torch.tensor(half)
    face_colors = colors if isinstance(colors, list) else [colors] * 6
    points, cols, normals = [], [], []
    for face in range(6):
        axis, sign = face // 2, 1.0 if face % 2 == 0 else -1.0
        others = [a for a in range(3) if a != axis]
        area_cm2 = 4 * float(half[others[0]] * half[others[1]]) * 1e4
        n = max(4, round(area_cm2 * n_per_cm2))
        uv = torch.rand(n, 2, generator=generator) * 2 - 1
        p = torch.zeros(n, 3)
        p[:, axis] = sign * half[axis]
        p[:, others[0]] = uv[:, 0] * half[others[0]]
        p[:, others[1]] = uv[:, 1] * half[others[1]]
        normal = torch.zeros(n, 3)
        normal[:, axis] = sign
        points.append(p + center)
        cols.append(torch.tensor(face_colors[face]).expand(n, 3))
        normals.append(normal)
    return torch.cat(points), torch.cat(cols), torch.cat(normals)


def object_cloud(kind: str, generator: torch.Generator, density: float) -> tuple[Tensor, Tensor, Tensor, float]:
    """An object's surface in its own frame: points, colours, normals ``(N, 3)`` each, and the
    height of its lowest point below its origin (metres, for resting it on the table)."""
    if kind not in _OBJECTS:
        raise ValueError(f"object kind: expected one of {', '.join(_OBJECTS)}, got {kind!r}")
    parts = [box_surface(c, h, col, density, generator) for c, h, col in _OBJECTS[kind]]
    bottom = max(h[2] - c[2] for c, h, _ in _OBJECTS[kind])
    return (*(torch.cat(x) for x in zip(*parts)), float(bottom))


def grasp_in_object(kind: str) -> Tensor:
    """The target gripper pose in the object's frame ``(4, 4)``."""
    top = max(c[2] + h[2] for c, h, _ in _OBJECTS[kind])
    behind = {"peg": -0.02, "plug": -0.005, "box": -0.01, "charger": -0.02}[kind]  # the charger: over its base
    return make_transform(_GRASP_R, torch.tensor([behind, 0.0, top - 0.005]))


def draw_scene(spec: SceneSpec, generator: torch.Generator) -> dict:
    """One scene: ``points (N, 3)``, ``colors (N, 3)``, the target ``pose (7,)`` (xyz + xyzw quaternion),
    the object's ``T_world_object (4, 4)`` and its ``kind``."""
    kind = spec.kinds[int(torch.randint(len(spec.kinds), (1,), generator=generator))]
    cloud, colors, normals, _ = object_cloud(kind, generator, spec.object_points_per_cm2)
    limits = torch.tensor([spec.tilt_deg, spec.tilt_deg, spec.yaw_deg]) * math.pi / 180
    euler = (torch.rand(3, generator=generator) * 2 - 1) * limits
    R = euler_to_matrix(euler[None])[0]
    xy = (torch.rand(2, generator=generator) * 2 - 1) * 0.15 + torch.tensor([0.05, 0.0])
    # Rest the turned object on the table: its lowest point at z = 0.
    lowest = (cloud @ R.T)[:, 2].min()
    t = torch.tensor([float(xy[0]), float(xy[1]), float(-lowest)])
    T = make_transform(R, t)
    world = cloud @ R.T + t
    seen = (normals @ R.T)[:, 2] > -0.3  # no camera looks at a face from below the table
    world, colors = world[seen], colors[seen]
    table = torch.rand(spec.table_points, 3, generator=generator) * torch.tensor([0.6, 0.6, 0.0]) - torch.tensor(
        [0.25, 0.3, 0.0]
    )
    table_colors = torch.tensor([0.55, 0.45, 0.35]) + torch.rand(spec.table_points, 3, generator=generator) * 0.08
    # Hidden under the object: table points inside a part's footprint, in the object's frame.
    local = (table - t) @ R  # R^T (p - t), row-wise
    under = torch.zeros(len(table), dtype=torch.bool)
    for center, half, _ in _OBJECTS[kind]:
        c, h = torch.tensor(center), torch.tensor(half)
        under |= ((local[:, :2] - c[:2]).abs() <= h[:2]).all(-1)
    table, table_colors = table[~under], table_colors[~under]
    points = torch.cat((world, table))
    points = points + torch.randn(points.shape, generator=generator) * spec.depth_noise
    target = T @ grasp_in_object(kind)
    return {
        "points": points.float(),
        "colors": torch.cat((colors, table_colors)).clamp(0, 1).float(),
        "pose": matrix_to_pose(target[None])[0].float(),
        "T_world_object": T,
        "kind": kind,
    }


def draw_batch(spec: SceneSpec, generator: torch.Generator, size: int) -> dict:
    """``size`` scenes padded to one cloud size: points, colors ``(B, N, 3)``, valid ``(B, N)``,
    pose ``(B, 7)``, kinds (list)."""
    return pad_scenes([draw_scene(spec, generator) for _ in range(size)])


class ScenePool:
    """A fixed set of ``size`` scenes, drawn once by ``draw(generator)`` from ``generator``, that
    training batches are chosen from with replacement: a demonstration set's worth of distinct
    scenes (``vihe train`` sees its demonstrations again and again), where fresh draws never
    repeat one. Any scene function serves (this probe's :func:`draw_scene`, the language probe's)."""

    def __init__(self, draw: Callable[[torch.Generator], dict], size: int, generator: torch.Generator) -> None:
        if size < 1:
            raise ValueError(f"a scene pool needs at least one scene, got {size}")
        self.scenes = [draw(generator) for _ in range(size)]

    def choose(self, generator: torch.Generator, size: int) -> list[dict]:
        """``size`` scenes of the pool, chosen uniformly with replacement."""
        return [self.scenes[int(i)] for i in torch.randint(len(self.scenes), (size,), generator=generator)]


def pad_clouds(scenes: list[dict]) -> dict:
    """The scenes' clouds padded to one size: points, colors ``(B, N, 3)``, valid ``(B, N)``."""
    size = len(scenes)
    n = max(s["points"].shape[0] for s in scenes)
    points = torch.zeros(size, n, 3)
    colors = torch.zeros(size, n, 3)
    valid = torch.zeros(size, n, dtype=torch.bool)
    for i, s in enumerate(scenes):
        k = s["points"].shape[0]
        points[i, :k], colors[i, :k], valid[i, :k] = s["points"], s["colors"], True
    return {"points": points, "colors": colors, "valid": valid}


def pad_scenes(scenes: list[dict]) -> dict:
    """Scenes of :func:`draw_scene` as one batch (see :func:`draw_batch`)."""
    return {
        **pad_clouds(scenes),
        "pose": torch.stack([s["pose"] for s in scenes]),
        "kinds": [s["kind"] for s in scenes],
    }
