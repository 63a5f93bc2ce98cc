"""Observation -> model inputs and model outputs -> action, kept out of the model (as LeRobot's
``processor_<name>.py``): what acting does around :meth:`VIHEPolicy.act`.

Preprocessing fuses the configured cameras into a world-frame cloud cropped to the workspace,
subsamples it to the point budget the policy was trained with (a fixed generator, so a decision
is reproducible) and builds the proprioception; postprocessing reads the last stage's pose, open
and collision decisions into an :class:`~vihe.policies.base.Action` and keeps every stage's detail.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from vihe.data.observation import Observation
from vihe.data.pointcloud import crop_to_bounds, fuse_point_cloud
from vihe.data.samples import proprioception, subsample_indices
from vihe.errors import VIHEError
from vihe.policies.base import Action
from vihe.policies.vihe.configuration import VIHEConfig

Tensor = torch.Tensor


@dataclass
class ModelInputs:
    """One decision's inputs to :meth:`VIHEPolicy.act` (a batch of one).

    Attributes:
        points, colors: ``(1, N, 3)`` world-frame cloud, colours in [0, 1].
        proprio: ``(1, 4)`` gripper open, finger joints, time (see ``vihe.data.samples.proprioception``).
        instructions: the one instruction, as a list.
        gripper_pose: ``(1, 7)`` the current gripper pose, world frame (read by policies with
            ``network.gripper_pose_input``).
    """

    points: Tensor
    colors: Tensor
    proprio: Tensor
    instructions: list[str]
    gripper_pose: Tensor | None = None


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
            keep = crop_to_bounds(observation.points, cfg.workspace)
            points = observation.points[keep].astype(np.float32)
            colors = observation.colors[keep].astype(np.float32) / 255.0
        else:
            points, colors = fuse_point_cloud(observation, cfg.data.cameras, cfg.workspace)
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

    @staticmethod
    def postprocess(results: list) -> Prediction:
        """``results``: the stages' ``StageResult`` (batch of one), the last one the answer."""
        last = results[-1]
        action = Action(
            pose=last.pose[0].cpu().numpy().astype(np.float64),
            gripper_open=bool(last.logits["open"][0].argmax() == 1),
            collision_avoidance=bool(last.logits["collision"][0].argmax() == 1),
        )
        return Prediction(
            action=action,
            stage_poses=[r.pose[0].cpu().numpy() for r in results],
            heatmaps=[torch.softmax(r.heatmap[0].flatten(1), -1).view_as(r.heatmap[0]).cpu().numpy() for r in results],
            views=[r.render.images[0].cpu().numpy() for r in results],
            stages=results,
        )
