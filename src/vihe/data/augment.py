"""Training-time augmentations, batched: PerAct's SE(3) scene perturbation, RVT's colour noise,
and VIHE's perturbed in-hand rig placement (:func:`in_hand_rig_placement`), optionally mixed
with the policy's own predictions (:func:`own_prediction_placement`).

The SE(3) perturbation draws, per sample, a translation ``t`` (uniform per axis up to
``max_translation``) and extrinsic xyz Euler angles (uniform up to ``max_rotation_deg``), and
moves the scene and the action together by ``x -> R (x - c) + c + t``. The pivot ``c`` is the
action's position (PerAct, RVT: the target moves by exactly ``t`` and the scene turns around it)
or the workspace centre (which can carry a target near the edge ~0.3 m away). A draw that would
put the action outside the workspace is redrawn (up to ``tries`` times, as PerAct); a sample with
no valid draw is left unperturbed. The training loop then switches off what the transform
carried out of the workspace cube (:func:`vihe.policies.vihe.processor_vihe.valid_inside_bounds`),
as PerAct re-crops after it.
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
    pivot: str = "action",
) -> tuple[Tensor, Tensor, Tensor]:
    """Perturb ``points (B, N, 3)`` and action ``pose (B, 7)`` (``pivot``: ``action`` or ``workspace``).

    Returns the moved points, the moved poses and the ``(B, 4, 4)`` transforms applied.
    """
    B = points.shape[0]
    lo = torch.tensor(bounds[:3], dtype=torch.float32)
    hi = torch.tensor(bounds[3:], dtype=torch.float32)
    p = pose[:, :3].float().cpu()
    if pivot == "action":
        center = p
    elif pivot == "workspace":
        center = ((lo + hi) / 2).expand(B, 3)
    else:
        raise ValueError(f"pivot: expected 'action' or 'workspace', got {pivot!r}")
    t = (torch.rand(tries, B, 3, generator=generator) * 2 - 1) * torch.tensor(max_translation)
    euler = (torch.rand(tries, B, 3, generator=generator) * 2 - 1) * torch.deg2rad(torch.tensor(max_rotation_deg))
    R = euler_to_matrix(euler)  # (tries, B, 3, 3)
    moved = torch.einsum("kbij,bj->kbi", R, p - center) + center + t  # (tries, B, 3)
    ok = ((moved >= lo) & (moved <= hi)).all(-1)  # (tries, B)
    first = torch.where(ok.any(0), ok.float().argmax(0), torch.full((B,), -1))
    Rb = torch.eye(3).expand(B, 3, 3).clone()
    tb = torch.zeros(B, 3)
    has = first >= 0
    idx = first.clamp(min=0)
    Rb[has] = R[idx, torch.arange(B)][has]
    # Full transform: x -> R (x - c) + c + t
    tb[has] = (center - (Rb @ center[..., None]).squeeze(-1) + t[idx, torch.arange(B)])[has]
    T = make_transform(Rb, tb).to(points.device)
    new_points = points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    new_pose = matrix_to_pose(T @ pose_to_matrix(pose.float()))
    return new_points, new_pose, T


def color_noise(colors: Tensor, level: float, generator: torch.Generator | None = None) -> Tensor:
    """RVT's image noise on ``colors (B, N, 3)`` in [0, 1]: a per-sample amplitude uniform in
    ``[0, level]``, uniform noise of that amplitude per point and channel, clamped to [0, 1]."""
    if level <= 0:
        return colors
    B = colors.shape[0]
    amplitude = torch.rand(B, 1, 1, generator=generator) * level
    noise = (torch.rand(colors.shape, generator=generator) * 2 - 1) * amplitude
    return (colors + noise.to(colors.device, colors.dtype)).clamp(0.0, 1.0)


def random_rotation(
    n: int, max_deg: tuple[float, float, float], generator, device, distribution: str = "uniform"
) -> Tensor:
    """Rotations from extrinsic xyz Euler angles within ``[-max, max]`` per axis: ``uniform``, or
    ``normal`` with std ``max / 3`` clipped at ``max``. ``-> (n, 3, 3)``."""
    limits = torch.deg2rad(torch.tensor(max_deg, dtype=torch.float32))
    if distribution == "normal":
        euler = (torch.randn(n, 3, generator=generator) * limits / 3).clamp(-limits, limits)
    else:
        euler = (torch.rand(n, 3, generator=generator) * 2 - 1) * limits
    return euler_to_matrix(euler).to(device)


def in_hand_rig_placement(
    gt_pose: Tensor,
    generator: torch.Generator | None,
    *,
    enabled: bool,
    translation: tuple[float, ...],
    rotation_deg: tuple[float, float, float],
    distribution: str = "uniform",
    frame: str = "gripper",
):
    """Where training attaches each in-hand rig: the ground truth ``gt_pose`` ``(B, 7)`` plus a
    random SE(3) perturbation per stage (``translation[stage - 1]`` metres per axis at most,
    ``rotation_deg`` as :func:`random_rotation`). ``frame``: ``gripper`` turns about the
    gripper's own axes (yaw = about the fingers, which the in-hand top view sees as an image
    rotation), ``world`` about the world axes. Returns ``(stage, previous result) -> (B, 7)``."""

    def place(stage: int, _previous) -> Tensor:
        if not enabled:
            return gt_pose
        B = gt_pose.shape[0]
        shift = (torch.rand(B, 3, generator=generator) * 2 - 1).to(gt_pose.device) * translation[stage - 1]
        D = random_rotation(B, rotation_deg, generator, gt_pose.device, distribution)
        R_gt = pose_to_matrix(gt_pose.float())[:, :3, :3]
        R = R_gt @ D if frame == "gripper" else D @ R_gt
        return matrix_to_pose(make_transform(R, gt_pose[:, :3].float() + shift))

    return place


def own_prediction_placement(place, probability: float, generator: torch.Generator | None):
    """Mix a training placement ``place`` (``(stage, previous result) -> (B, 7)``, e.g.
    :func:`in_hand_rig_placement`) with the policy's own predictions: per sample, with
    ``probability`` the rig goes at the previous stage's decoded ``pose`` ``(B, 7)`` instead. The
    draws come from ``generator`` after ``place``'s own (which always draws, so the perturbations
    do not depend on the coin). Returns ``(stage, previous result) -> (B, 7)``."""

    def place_or_own(stage: int, previous) -> Tensor:
        placed = place(stage, previous)
        own = previous.pose
        if own is None:
            raise ValueError("placing rigs at the policy's own predictions needs the previous stage's decoded pose")
        take = torch.rand(placed.shape[0], generator=generator) < probability
        return torch.where(take.to(placed.device)[:, None], own.to(placed.dtype), placed)

    return place_or_own
