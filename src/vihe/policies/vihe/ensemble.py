"""Test-time ensemble over turned scenes (``action.test_time_yaws_deg``).

Training turns every scene about the vertical axis through its action by up to
``augmentation.scene_rotation_deg`` (PerAct's augmentation), so the policy has learned to answer
for turned copies of a scene as well. Acting can use that: decide once on the scene as it is,
turn the cloud (and the gripper pose the policy may read) about the vertical axis through that
first answer by each configured yaw, decide on all turned copies in one batch, turn their answers
back, and take their consensus. Each answer carries its own discretisation and reading noise
(the translation grid, the 5-degree rotation classes), which the consensus averages out.

The consensus is robust to an answer that went elsewhere (another object, a rotation
symmetric to the right one: a cube grasped 90 degrees off is as good a grasp, but the average of
the two is not): the medoid answer (least summed distance to the others) and the answers within
:data:`INLIER_METRES` and :data:`INLIER_DEG` of it are averaged, positions arithmetically,
rotations by the normalised sum of sign-aligned quaternions, the gripper and collision decisions
by their mean probabilities.
"""

from __future__ import annotations

import math

import torch

from vihe.geometry.se3 import (
    euler_to_matrix,
    make_transform,
    matrix_to_pose,
    pose_to_matrix,
    quat_angle,
    quat_normalize,
    transform_points,
)

Tensor = torch.Tensor

INLIER_METRES = 0.02
"""Answers farther than this from the medoid's position are left out of the average."""

INLIER_DEG = 15.0
"""Answers whose rotation is farther than this from the medoid's are left out of the average."""


def yaw_transforms(pivot: Tensor, yaws_deg: list[float] | tuple[float, ...]) -> Tensor:
    """Turns about the vertical axis through ``pivot (3,)``: ``x -> Rz(yaw) (x - pivot) + pivot``.
    ``-> (K, 4, 4)`` float32 on the pivot's device."""
    yaw = torch.deg2rad(torch.tensor(list(yaws_deg), dtype=torch.float32, device=pivot.device))
    R = euler_to_matrix(torch.stack((torch.zeros_like(yaw), torch.zeros_like(yaw), yaw), -1))
    pivot = pivot.float()
    return make_transform(R, pivot - (R @ pivot[:, None]).squeeze(-1))


def turn_points(points: Tensor, T: Tensor) -> Tensor:
    """``points (1, N, 3)`` or ``(K, N, 3)`` moved by each of ``T (K, 4, 4)`` ``-> (K, N, 3)``."""
    return transform_points(T, points.float())


def turn_poses(poses: Tensor, T: Tensor) -> Tensor:
    """Poses ``(K, 7)`` (xyz + xyzw) moved by ``T (K, 4, 4)`` ``-> (K, 7)``."""
    return matrix_to_pose(T @ pose_to_matrix(poses.float()))


def consensus(poses: Tensor, open_prob: Tensor, collision_prob: Tensor) -> tuple[Tensor, float, float, Tensor]:
    """The consensus of ``K`` answers in one frame.

    Args:
        poses: ``(K, 7)`` positions + xyzw quaternions; open_prob, collision_prob: ``(K,)`` the
            probability of "open" / "use collision avoidance" of each answer.
    Returns:
        pose ``(7,)``, open probability, collision probability, and the ``(K,)`` bool mask of the
        answers that were averaged (always including the medoid).
    """
    p = poses[:, :3].double()
    q = quat_normalize(poses[:, 3:].double())
    metres = torch.cdist(p, p)
    degrees = torch.rad2deg(quat_angle(q[:, None], q[None]))
    scaled = metres / INLIER_METRES + degrees / INLIER_DEG
    medoid = int(scaled.sum(1).argmin())
    inliers = (metres[medoid] <= INLIER_METRES) & (degrees[medoid] <= INLIER_DEG)
    inliers[medoid] = True
    position = p[inliers].mean(0)
    aligned = torch.where((q[inliers] @ q[medoid] < 0)[:, None], -q[inliers], q[inliers])
    quat = aligned.sum(0)
    quat = quat / quat.norm().clamp(min=1e-12)
    pose = torch.cat((position, quat)).to(poses.dtype)
    return pose, float(open_prob[inliers].double().mean()), float(collision_prob[inliers].double().mean()), inliers


def check_yaws(yaws_deg: tuple[float, ...]) -> None:
    """Raise ``ValueError`` for yaws that are not finite angles within +-180 degrees."""
    for yaw in yaws_deg:
        if not (math.isfinite(yaw) and -180.0 <= yaw <= 180.0):
            raise ValueError(f"each yaw must be a finite angle within [-180, 180] degrees, got {yaw}")
