"""The training loss of one stage: its targets (a Gaussian heatmap per view around the projected
ground-truth position, the ground-truth rotation's bins relative to the stage's reference) and the
cross-entropies of every head against them; and the checks of a training batch's shapes.
"""

from __future__ import annotations

import torch

from vihe.errors import ShapeError
from vihe.geometry.se3 import (
    GIMBAL_SNAP_DEG,
    geodesic_angle,
    matrix_to_euler,
    pose_to_matrix,
    rotation_6d_to_matrix,
    span_bins,
    span_bins_soft,
)
from vihe.policies.vihe.configuration import VIHEConfig
from vihe.policies.vihe.heads import classification_losses, heatmap_loss, heatmap_targets

Tensor = torch.Tensor


def relative_euler(R_reference: Tensor, gt_pose: Tensor) -> Tensor:
    """The rotation of ``gt_pose (B, 7)`` relative to ``R_reference (B, 3, 3)`` as extrinsic xyz
    Euler angles ``(B, 3)`` float64, radians (what a stage's rotation classes discretise)."""
    R_gt = pose_to_matrix(gt_pose.float())[:, :3, :3]
    return matrix_to_euler((R_reference.transpose(-1, -2) @ R_gt).double(), GIMBAL_SNAP_DEG)


def rotation_classes(config: VIHEConfig, stage: int, R_reference: Tensor, gt_pose: Tensor) -> Tensor:
    """The rotation classes ``(B, 3)`` int64 of ground truth ``gt_pose (B, 7)`` at ``stage`` with
    reference ``R_reference (B, 3, 3)``: :func:`stage_targets`' ``rotation``, known before the stage's
    head runs (the autoregressive head is conditioned on them in training)."""
    with torch.no_grad(), torch.autocast(gt_pose.device.type, enabled=False):
        n_bins = round(360.0 / config.action.rotation_resolution_deg)
        euler = relative_euler(R_reference, gt_pose)
        return span_bins(euler, n_bins, config.rotation_span_deg(stage)).to(gt_pose.device)


def stage_targets(config: VIHEConfig, result, gt_pose: Tensor) -> dict[str, Tensor]:
    """Training targets of one stage (a ``StageResult``) for ground truth ``gt_pose`` ``(B, 7)``:
    translation heatmaps ``(B, V, H*W)``, which views see the target ``(B, V)``, and rotation
    bins ``(B, 3)`` relative to the stage's reference, with their soft version ``(B, 3, n_bins)``
    under ``rotation_soft`` when ``action.rotation_label_sigma_deg > 0``, and the true correction
    ``(B, 3, 3)`` under ``relative_rotation`` at stages with a continuous rotation head. Float32
    even under autocast."""
    with torch.no_grad(), torch.autocast(gt_pose.device.type, enabled=False):
        gt_pose = gt_pose.float()
        uv, depth = result.cameras.project(gt_pose[:, None, :3])
        visible = result.cameras.in_view(uv, depth)[..., 0]
        action = config.action
        heatmaps = heatmap_targets(uv[:, :, 0], config.rig.image_size, action.heatmap_sigma, action.heatmap_truncate)
        n_bins = round(360.0 / action.rotation_resolution_deg)
        euler = relative_euler(result.R_reference, gt_pose)
        span = config.rotation_span_deg(result.stage)
        targets = {
            "heatmap": heatmaps,
            "visible": visible,
            "rotation": span_bins(euler, n_bins, span).to(gt_pose.device),
        }
        if action.rotation_label_sigma_deg > 0:
            soft = span_bins_soft(euler, n_bins, span, action.rotation_label_sigma_deg)
            targets["rotation_soft"] = soft.to(gt_pose.device)
        if config.continuous_rotation(result.stage):
            R_gt = pose_to_matrix(gt_pose)[:, :3, :3]
            targets["relative_rotation"] = result.R_reference.transpose(-1, -2) @ R_gt
        return targets


def residual_rotation_loss(rotation_6d: Tensor, target: Tensor) -> Tensor:
    """Geodesic angle (radians) between a head's 6D correction ``(B, 6)`` and the true
    correction ``(B, 3, 3)``, in float32 even under autocast. ``-> (B,)``."""
    with torch.autocast(rotation_6d.device.type, enabled=False):
        return geodesic_angle(rotation_6d_to_matrix(rotation_6d.float()), target.float())


def stage_losses(
    config: VIHEConfig, result, gt_pose: Tensor, gt_open: Tensor, gt_collision: Tensor
) -> dict[str, Tensor]:
    """Per-sample losses of one stage, each ``(B,)``: translation, rotation, open, collision, and
    ``rotation_residual`` (the weighted :func:`residual_rotation_loss`) at stages with a
    continuous rotation head. A sample no view sees the target of has no translation loss (0)."""
    targets = stage_targets(config, result, gt_pose)
    losses = classification_losses(
        result.logits, targets["rotation"], gt_open, gt_collision, targets.get("rotation_soft")
    )
    losses["translation"] = heatmap_loss(result.heatmap, targets["heatmap"], targets["visible"])
    if "relative_rotation" in targets:
        angle = residual_rotation_loss(result.logits["rotation_6d"], targets["relative_rotation"])
        losses["rotation_residual"] = config.action.continuous_rotation_loss_weight * angle
    return losses


def check_batch(batch: dict) -> None:
    """Clear errors for malformed training batches (shapes only: no device synchronisation)."""
    for key in ("points", "colors", "proprio", "pose", "open", "collision"):
        if key not in batch:
            raise ShapeError(f"batch: missing {key!r}")
    pts = batch["points"]
    if pts.dim() != 3 or pts.shape[-1] != 3:
        raise ShapeError(f"batch points: expected (B, N, 3), got {tuple(pts.shape)}")
    B, N = pts.shape[:2]
    expected = {
        "colors": (B, N, 3),
        "valid": (B, N),
        "pose": (B, 7),
        "proprio": (B, 4),
        "gripper_pose": (B, 7),
        "open": (B,),
        "collision": (B,),
    }
    for key, shape in expected.items():
        if key in batch and batch[key] is not None and tuple(batch[key].shape) != shape:
            raise ShapeError(f"batch {key}: expected {shape}, got {tuple(batch[key].shape)}")
