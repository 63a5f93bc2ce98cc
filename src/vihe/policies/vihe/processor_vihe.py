"""Observation -> model inputs and model outputs -> action, kept out of the model (as LeRobot's
``processor_<name>.py``): what acting does around :meth:`VIHEPolicy.act`, and the input encodings
training shares with it (:func:`proprioception`, :func:`subsample_indices`, read by
``vihe.data.samples``; :func:`valid_inside_bounds`, the training loop's re-crop).

Preprocessing fuses the configured cameras into a world-frame cloud cropped to the workspace,
subsamples it to the point budget the policy was trained with (a fixed generator, so a decision
is reproducible) and builds the proprioception; :meth:`VIHEProcessor.turn` makes the turned
copies the test-time ensemble decides on. Postprocessing reads the last stage's pose, open and
collision decisions (or the ensemble's consensus) into an :class:`~vihe.policies.base.Action`
(:func:`to_action`) and keeps every stage's detail.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from vihe.data.observation import Observation
from vihe.data.pointcloud import drop_outliers, fuse_point_cloud, points_inside_bounds
from vihe.errors import VIHEError
from vihe.policies.base import Action
from vihe.policies.vihe.configuration import VIHEConfig
from vihe.policies.vihe.ensemble import turn_points, turn_poses

Tensor = torch.Tensor

PROPRIO_TIME = 3
"""The column of :func:`proprioception` that holds the episode time."""


def proprioception(gripper_open: Tensor, finger_joints: Tensor, step: Tensor, max_steps: int) -> Tensor:
    """``(B,), (B, 2), (B,) -> (B, 4)``: open, finger joints, episode time ``1 .. -1`` over the decisions (RVT)."""
    time = (1.0 - step.float() / float(max_steps - 1)) * 2.0 - 1.0
    return torch.cat((gripper_open.float()[:, None], finger_joints.float(), time[:, None]), -1)


def subsample_indices(n: int, max_points: int, generator: torch.Generator | None) -> np.ndarray | None:
    """Sorted random subset of ``max_points`` of ``n`` points, or None to keep all."""
    if not max_points or n <= max_points:
        return None
    return torch.randperm(n, generator=generator)[:max_points].sort().values.numpy()


def valid_inside_bounds(points: Tensor, valid: Tensor | None, bounds: tuple[float, ...]) -> Tensor:
    """The valid mask ``(B, N)`` with every point of ``points (B, N, 3)`` outside the workspace
    ``bounds`` switched off (``valid`` None: all points valid). The points stay (a batch keeps its
    shape); the renderer skips the switched-off ones."""
    lo = torch.tensor(bounds[:3], dtype=points.dtype, device=points.device)
    hi = torch.tensor(bounds[3:], dtype=points.dtype, device=points.device)
    inside = ((points >= lo) & (points <= hi)).all(-1)
    return inside if valid is None else valid & inside


def to_action(pose: Tensor, gripper_open: bool, collision_avoidance: bool) -> Action:
    """The :class:`Action` of one decision: ``pose (7,)`` world xyz + xyzw (as float64)."""
    return Action(
        pose=pose.cpu().numpy().astype(np.float64),
        gripper_open=bool(gripper_open),
        collision_avoidance=bool(collision_avoidance),
    )


@dataclass
class ModelInputs:
    """Inputs to :meth:`VIHEPolicy.act` for ``B`` scenes (one per decision from
    :meth:`VIHEProcessor.preprocess`; ``K`` per scene after :meth:`VIHEProcessor.turn`).

    Attributes:
        points, colors: ``(B, N, 3)`` world-frame cloud, colours in [0, 1].
        proprio: ``(B, 4)`` gripper open, finger joints, time (:func:`proprioception`).
        instructions: ``B`` instruction strings, or their ``(B, L, D)`` embeddings.
        gripper_pose: ``(B, 7)`` the current gripper pose, world frame (read by policies with
            ``network.gripper_pose_input``).
        valid: ``(B, N)`` which points count (None: all of them).
    """

    points: Tensor
    colors: Tensor
    proprio: Tensor
    instructions: list[str] | Tensor
    gripper_pose: Tensor | None = None
    valid: Tensor | None = None


@dataclass
class Consensus:
    """The test-time ensemble's decision for ``B`` scenes (:meth:`VIHEPolicy.consensus_of_turns`).

    Attributes:
        pose: ``(B, 7)`` world pose; open, collision: ``(B,)`` probabilities.
        detail: per scene ``yaws_deg``, every answer's world pose ``(K + 1, 7)``, which were averaged.
    """

    pose: Tensor
    open: Tensor
    collision: Tensor
    detail: dict


@dataclass
class Prediction:
    """The answer of :meth:`VIHEPolicy.predict` for one observation."""

    action: Action
    stage_poses: list[np.ndarray]  # per stage (7,) world pose
    heatmaps: list[np.ndarray]  # per stage (V, H, W) softmax probabilities
    views: list[np.ndarray]  # per stage (V, 7, H, W) renders
    stages: list = field(repr=False, default_factory=list)  # the StageResults themselves
    # With ``action.test_time_yaws_deg``: the yaws, every answer's world pose and which were averaged.
    ensemble: dict | None = None


class VIHEProcessor:
    """Turns observations into :class:`ModelInputs` and stage results into a :class:`Prediction`."""

    def __init__(self, config: VIHEConfig) -> None:
        self.config = config

    def preprocess(self, observation: Observation, instruction: str, step: int, device) -> ModelInputs:
        """``step``: keyframe decisions made so far in the episode (the proprioception's time)."""
        cfg = self.config
        if observation.points is not None:  # fused by the caller (a server's point request)
            keep = points_inside_bounds(observation.points, cfg.workspace)
            points = observation.points[keep].astype(np.float32)
            colors = observation.colors[keep].astype(np.float32) / 255.0
        else:
            points, colors = fuse_point_cloud(observation, cfg.data.cameras, cfg.workspace, cfg.data.depth_median)
        points, colors = drop_outliers(points, colors, cfg.data.outlier_voxel, cfg.data.outlier_min_points)
        if len(points) == 0:
            raise VIHEError("the observation has no point inside the workspace; check cameras and workspace bounds")
        keep = subsample_indices(len(points), cfg.data.max_points, torch.Generator().manual_seed(0))
        if keep is not None:  # the point density the policy was trained with
            points, colors = points[keep], colors[keep]
        proprio = proprioception(
            torch.tensor([observation.gripper_open]),
            torch.from_numpy(observation.gripper_joint_positions)[None],
            torch.tensor([step]),
            cfg.data.max_keyframe_steps,
        )
        return ModelInputs(
            points=torch.from_numpy(points)[None].to(device),
            colors=torch.from_numpy(colors)[None].to(device),
            proprio=proprio.to(device),
            instructions=[instruction],
            gripper_pose=torch.as_tensor(np.asarray(observation.gripper_pose, np.float32))[None].to(device),
        )

    def turn(self, inputs: ModelInputs, T: Tensor) -> ModelInputs:
        """``K`` copies of each of the ``B`` scenes, copy ``k`` of scene ``b`` moved by
        ``T[b, k]`` (``T (B, K, 4, 4)``), cropped to the workspace again (what a turn carries out
        of it is switched off, as training's re-crop does) ``-> B * K`` scenes, scene-major.
        ``inputs.instructions``: the ``(B, L, D)`` embeddings."""
        K, flat = T.shape[1], T.flatten(0, 1)

        def repeat(x: Tensor) -> Tensor:
            return x.repeat_interleave(K, 0)

        points = turn_points(repeat(inputs.points), flat)
        return ModelInputs(
            points=points,
            colors=repeat(inputs.colors),
            proprio=repeat(inputs.proprio),
            instructions=repeat(inputs.instructions),
            gripper_pose=None if inputs.gripper_pose is None else turn_poses(repeat(inputs.gripper_pose), flat),
            valid=valid_inside_bounds(
                points, None if inputs.valid is None else repeat(inputs.valid), tuple(self.config.workspace)
            ),
        )

    @staticmethod
    def postprocess(results: list, consensus: Consensus | None = None) -> Prediction:
        """``results``: the stages' ``StageResult`` (batch of one), the last one the answer unless
        the ensemble's ``consensus`` (of the same decision) is given."""
        last = results[-1]
        if consensus is None:
            action = to_action(
                last.pose[0], last.logits["open"][0].argmax() == 1, last.logits["collision"][0].argmax() == 1
            )
        else:
            action = to_action(consensus.pose[0], consensus.open[0] > 0.5, consensus.collision[0] > 0.5)
        return Prediction(
            action=action,
            stage_poses=[r.pose[0].cpu().numpy() for r in results],
            heatmaps=[torch.softmax(r.heatmap[0].flatten(1), -1).view_as(r.heatmap[0]).cpu().numpy() for r in results],
            views=[r.render.images[0].cpu().numpy() for r in results],
            stages=results,
            ensemble=None if consensus is None else {key: value[0] for key, value in consensus.detail.items()},
        )
