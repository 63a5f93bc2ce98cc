"""PerAct's scene SE(3) augmentation, batched: move the scene and the action together.

Each sample draws a translation (uniform per axis up to ``max_translation``) and extrinsic xyz
Euler angles (uniform up to ``max_rotation_deg``) about the workspace centre. A draw that would
put the action's position outside the workspace is redrawn (up to ``tries`` times, as PerAct);
a sample with no valid draw is left unperturbed.
"""

from __future__ import annotations

import torch

from vihe.geometry.se3 import euler_to_matrix, make_transform, matrix_to_pose, pose_to_matrix

Tensor = torch.Tensor


def scene_se3_augmentation(
    points: Tensor,
    pose: Tensor,
    bounds: tuple[float, ...],
    max_translation: tuple[float, float, float],
    max_rotation_deg: tuple[float, float, float],
    generator: torch.Generator | None = None,
    tries: int = 10,
) -> tuple[Tensor, Tensor, Tensor]:
    """Perturb ``points (B, N, 3)`` and action ``pose (B, 7)``.

    Returns the moved points, the moved poses and the ``(B, 4, 4)`` transforms applied.
    """
    B = points.shape[0]
    lo = torch.tensor(bounds[:3], dtype=torch.float32)
    hi = torch.tensor(bounds[3:], dtype=torch.float32)
    center = (lo + hi) / 2
    t = (torch.rand(tries, B, 3, generator=generator) * 2 - 1) * torch.tensor(max_translation)
    euler = (torch.rand(tries, B, 3, generator=generator) * 2 - 1) * torch.deg2rad(torch.tensor(max_rotation_deg))
    R = euler_to_matrix(euler)  # (tries, B, 3, 3)
    p = pose[:, :3].float().cpu()
    moved = torch.einsum("kbij,bj->kbi", R, p - center) + center + t  # (tries, B, 3)
    ok = ((moved >= lo) & (moved <= hi)).all(-1)  # (tries, B)
    first = torch.where(ok.any(0), ok.float().argmax(0), torch.full((B,), -1))
    Rb = torch.eye(3).expand(B, 3, 3).clone()
    tb = torch.zeros(B, 3)
    has = first >= 0
    idx = first.clamp(min=0)
    Rb[has] = R[idx, torch.arange(B)][has]
    # Full transform: x -> R (x - c) + c + t
    tb[has] = (center - (Rb @ center[:, None]).squeeze(-1) + t[idx, torch.arange(B)])[has]
    T = make_transform(Rb, tb).to(points.device)
    new_points = points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    new_pose = matrix_to_pose(T @ pose_to_matrix(pose.float()))
    return new_points, new_pose, T
