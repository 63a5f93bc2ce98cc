"""The VIHE policy: one stage loop for training and acting, the loss, and the user-facing interface.

``VIHEPolicy.forward(batch) -> (loss, info)`` trains; ``select_action`` / ``predict`` act. Both
go through :meth:`VIHEPolicy.run_stages`, which differs between them only in where each in-hand
rig is placed: at the ground truth plus a random perturbation (training) or at the previous
stage's prediction (acting).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vihe.config import save_json
from vihe.data.observation import Observation
from vihe.data.pointcloud import fuse_point_cloud
from vihe.data.samples import proprioception, subsample_indices
from vihe.errors import ShapeError, VIHEError
from vihe.geometry.cameras import OrthographicCameras
from vihe.geometry.se3 import (
    bins_circular_mean,
    bins_to_euler,
    euler_to_matrix,
    make_transform,
    matrix_to_bins,
    matrix_to_pose,
    pose_to_matrix,
)
from vihe.language.encoders import EmbeddingCache, build_encoder
from vihe.policies.base import Action
from vihe.policies.vihe.configuration import VIHEConfig, load_saved_config
from vihe.policies.vihe.heads import ActionHead, best_candidate, classification_losses, heatmap_loss, heatmap_targets
from vihe.policies.vihe.modeling import StageCache, VIHENetwork, patch_positions, stage_input
from vihe.rendering.rasterizer import Render, rasterize
from vihe.rendering.rigs import VIEW_NAMES, Workspace, cube_rig, in_hand_frame, stage_half_size, workspace_rig

Tensor = torch.Tensor


@dataclass
class StageResult:
    """What one stage saw and predicted, for a batch of ``B`` scenes.

    Attributes:
        cameras: the stage's 5 views; render: its images ``(B, V, 7, H, W)``.
        T_world_rig: ``(B, 4, 4)`` the rig frame; half_size: its cube half side (metres).
        R_reference: ``(B, 3, 3)`` the rotation the stage's rotation bins are relative to.
        heatmap: ``(B, V, H, W)`` translation logits; logits: rotation/open/collision logits.
        pose: ``(B, 7)`` predicted pose (None when not requested).
    """

    stage: int
    cameras: OrthographicCameras
    render: Render
    T_world_rig: Tensor
    half_size: float
    R_reference: Tensor
    heatmap: Tensor
    logits: dict[str, Tensor]
    pose: Tensor | None = None


@dataclass
class Prediction:
    """The answer of :meth:`VIHEPolicy.predict` for one observation."""

    action: Action
    stage_poses: list[np.ndarray]
    heatmaps: list[np.ndarray]  # per stage (V, H, W) softmax probabilities
    views: list[np.ndarray]  # per stage (V, 7, H, W) renders
    stages: list[StageResult] = field(repr=False, default_factory=list)


def full_precision(device: torch.device):
    """Switch a surrounding autocast off (geometry, targets and decoding run in float32)."""
    return torch.autocast(device.type, enabled=False)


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


class _Stopwatch:
    """Adds wall time between laps to ``timings[name]``; a no-op when ``timings`` is None."""

    def __init__(self, timings: dict | None, device: torch.device) -> None:
        self.timings, self.device = timings, device
        self.last = self._now()

    def _now(self) -> float:
        if self.timings is None:
            return 0.0
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        import time

        return time.perf_counter()

    def lap(self, name: str) -> None:
        if self.timings is not None:
            now = self._now()
            self.timings[name] = self.timings.get(name, 0.0) + now - self.last
            self.last = now


class VIHEPolicy(nn.Module):
    """The VIHE network, its per-stage heads and the stage loop around the renderer."""

    def __init__(self, config: VIHEConfig, language: EmbeddingCache | None = None) -> None:
        super().__init__()
        self.config = config
        self.decisions = 0  # keyframe decisions since reset() (the proprioception's time input)
        self.workspace = Workspace(tuple(config.workspace))
        self.network = VIHENetwork(config)
        nb = round(360.0 / config.action.rotation_resolution_deg)
        net = config.network
        self.heads = nn.ModuleList(
            ActionHead(len(VIEW_NAMES), net.feature_channels, net.dim, net.head_hidden, nb, net.detach_heatmap_weights)
            for _ in range(config.num_stages)
        )
        lang = config.language
        self.language = language or EmbeddingCache(
            lambda: build_encoder(lang.encoder, lang.max_tokens, lang.clip_weights), lang.embedding_dim, lang.max_tokens
        )

    # ----------------------------------------------------------------------------- geometry
    @property
    def device(self) -> torch.device:
        return self.network.lang_pos.device

    def candidate_resolution(self) -> int:
        return self.config.network.candidate_resolution or self.config.rig.image_size

    def placement(self, stage: int) -> str:
        return "outside_in" if stage == 0 else self.config.rig.in_hand_placement

    def rig_frame(self, stage: int, rig_pose: Tensor | None, batch: int) -> tuple[Tensor, float]:
        """``(B, 4, 4)`` rig frame and cube half size of ``stage``."""
        ws, device = self.workspace, self.device
        if stage == 0:
            center = torch.tensor(ws.center, dtype=torch.float32, device=device)
            return make_transform(
                torch.eye(3, device=device).expand(batch, 3, 3), center.expand(batch, 3)
            ), ws.half_size
        rig = self.config.rig
        return in_hand_frame(rig_pose.float(), rig.rotate_with_gripper, rig.in_hand_frame), stage_half_size(
            ws, stage, rig.zoom
        )

    def reference_rotation(self, stage: int, rig_pose: Tensor | None, batch: int) -> Tensor:
        if stage == 0 or not self.config.action.relative_refinement:
            return torch.eye(3, device=self.device).expand(batch, 3, 3)
        return pose_to_matrix(rig_pose.float())[:, :3, :3]

    # ---------------------------------------------------------------------------- the loop
    def run_stages(
        self,
        points: Tensor,
        colors: Tensor,
        valid: Tensor | None,
        proprio: Tensor,
        language: Tensor,
        num_stages: int,
        next_rig_pose: Callable[[int, StageResult], Tensor],
        predict: bool = True,
        timings: dict[str, float] | None = None,
    ) -> list[StageResult]:
        """Run stages ``0 .. num_stages - 1``.

        Args:
            points, colors: ``(B, N, 3)`` world-frame clouds; valid ``(B, N)`` or None.
            proprio: ``(B, 4)``; language: ``(B, L, D)`` instruction tokens.
            next_rig_pose: ``(stage, previous StageResult) -> (B, 7)`` where the rig of ``stage``
                (>= 1) is attached: the prediction when acting, a perturbed ground truth in training.
            predict: compute each stage's pose (argmax); training can skip it.
            timings: if given, seconds spent in ``render``, ``network`` and ``head`` are added to
                it (synchronising the device at each boundary, so only for benchmarks).
        """
        cfg, B = self.config, points.shape[0]
        p = cfg.network.patch_size
        cache, results = StageCache(), []
        center = torch.tensor(self.workspace.center, dtype=torch.float32, device=points.device)
        clock = _Stopwatch(timings, points.device)
        for stage in range(num_stages):
            # Geometry stays in float32 under a bf16 autocast: a bf16 world coordinate is only good
            # to ~4 mm, which would blur the in-hand rigs and the targets of the zoomed stages.
            with torch.no_grad(), full_precision(points.device):
                rig_pose = None if stage == 0 else next_rig_pose(stage, results[-1]).detach().float()
                T_world_rig, half = self.rig_frame(stage, rig_pose, B)
                cameras = (
                    workspace_rig(self.workspace, cfg.rig.image_size, B, points.device)
                    if stage == 0
                    else cube_rig(T_world_rig, half, cfg.rig.image_size, cfg.rig.in_hand_placement)
                )
                render = rasterize(
                    points.float(), colors.float(), cameras, valid=valid, splat_radius=cfg.rig.splat_radius
                )
                inputs = stage_input(
                    render.images,
                    render.mask,
                    torch.linalg.inv(T_world_rig),
                    torch.full((B,), half, device=points.device),
                    cameras.far,
                )
                S = cfg.rig.image_size
                c = torch.arange(S // p, device=points.device, dtype=torch.float32) * p + (p - 1) / 2
                uv = torch.stack(torch.meshgrid(c, c, indexing="xy"), -1).reshape(1, 1, -1, 2).expand(B, 5, -1, 2)
                mid = ((cameras.near + cameras.far) / 2)[..., None].expand(B, 5, uv.shape[2])
                fallback = cameras.unproject(uv, mid)
                positions = patch_positions(render.xyz, render.mask, p, fallback, center, self.workspace.half_size)
            clock.lap("render")
            out = self.network.forward_stage(stage, inputs, positions, proprio, cache, language)
            clock.lap("network")
            logits = self.heads[stage](out["heatmap"], out["features"], out["pooled"])
            with full_precision(points.device):
                R_ref = self.reference_rotation(stage, rig_pose, B)
                result = StageResult(stage, cameras, render, T_world_rig, half, R_ref, out["heatmap"].float(), logits)
                if predict:
                    result.pose = self.stage_pose(result)
            clock.lap("head")
            results.append(result)
        return results

    @torch.no_grad()
    def stage_pose(self, result: StageResult) -> Tensor:
        """Decode a stage's heads into world poses ``(B, 7)``."""
        unit = best_candidate(result.heatmap, self.placement(result.stage), self.candidate_resolution())
        local = unit * result.half_size
        T = result.T_world_rig
        position = (T[:, :3, :3] @ local[..., None]).squeeze(-1) + T[:, :3, 3]
        R = result.R_reference @ euler_to_matrix(self.stage_rotation(result)).to(T.device)
        return matrix_to_pose(make_transform(R, position))

    def stage_rotation(self, result: StageResult) -> Tensor:
        """A stage's rotation classes as extrinsic xyz Euler angles ``(B, 3)`` (radians) relative to
        its ``R_reference``: the argmax at stage 0 (and for absolute stages), the circular mean of
        the class distribution for relative stages unless ``action.refinement_rotation_decoding``
        says ``argmax``."""
        action = self.config.action
        logits = result.logits["rotation"]
        relative = result.stage > 0 and action.relative_refinement
        if relative and action.refinement_rotation_decoding == "mean":
            return bins_circular_mean(logits.float(), action.rotation_resolution_deg)
        return bins_to_euler(logits.argmax(-1), action.rotation_resolution_deg)

    # --------------------------------------------------------------------------- training
    def encode_language(self, instructions: list[str]) -> Tensor:
        return self.language.get(list(instructions)).to(self.device)

    def in_hand_rig_pose(self, gt_pose: Tensor, generator: torch.Generator | None) -> Callable:
        """Training placement: ground truth plus a random SE(3) perturbation per stage."""
        aug = self.config.augmentation

        def place(stage: int, _previous: StageResult) -> Tensor:
            if not aug.in_hand:
                return gt_pose
            B = gt_pose.shape[0]
            limit = aug.in_hand_translation[stage - 1]
            shift = (torch.rand(B, 3, generator=generator) * 2 - 1).to(gt_pose.device) * limit
            D = random_rotation(
                B, aug.in_hand_rotation_deg, generator, gt_pose.device, aug.in_hand_rotation_distribution
            )
            R_gt = pose_to_matrix(gt_pose.float())[:, :3, :3]
            # "gripper": D about the gripper's own axes (yaw = about the fingers, which the in-hand
            # top view sees as an image rotation); "world": about the world axes.
            R = R_gt @ D if aug.in_hand_rotation_frame == "gripper" else D @ R_gt
            return matrix_to_pose(make_transform(R, gt_pose[:, :3].float() + shift))

        return place

    def stage_targets(self, result: StageResult, gt_pose: Tensor) -> dict[str, Tensor]:
        """Training targets of one stage: translation heatmaps ``(B, V, H*W)`` (+ which views see
        the target, ``(B, V)``) and rotation bins ``(B, 3)`` relative to the stage's reference."""
        with torch.no_grad(), full_precision(gt_pose.device):
            return self._stage_targets(result, gt_pose.float())

    def _stage_targets(self, result: StageResult, gt_pose: Tensor) -> dict[str, Tensor]:
        cfg = self.config
        uv, depth = result.cameras.project(gt_pose[:, None, :3].float())
        visible = result.cameras.in_view(uv, depth)[..., 0]
        heatmaps = heatmap_targets(
            uv[:, :, 0], cfg.rig.image_size, cfg.action.heatmap_sigma, cfg.action.heatmap_truncate
        )
        R_gt = pose_to_matrix(gt_pose.float())[:, :3, :3]
        relative = result.R_reference.transpose(-1, -2) @ R_gt
        bins = matrix_to_bins(relative, cfg.action.rotation_resolution_deg).to(gt_pose.device)
        return {"heatmap": heatmaps, "visible": visible, "rotation": bins}

    def stage_losses(
        self, result: StageResult, gt_pose: Tensor, gt_open: Tensor, gt_collision: Tensor
    ) -> dict[str, Tensor]:
        """Per-sample losses of one stage, each ``(B,)``."""
        targets = self.stage_targets(result, gt_pose)
        losses = classification_losses(result.logits, targets["rotation"], gt_open, gt_collision)
        losses["translation"] = heatmap_loss(result.heatmap, targets["heatmap"], targets["visible"])
        return losses

    def forward(self, batch: dict, generator: torch.Generator | None = None) -> tuple[Tensor, dict]:
        """Training loss over all stages. ``batch``: points, colors, valid, proprio, instruction,
        pose ``(B, 7)``, open ``(B,)``, collision ``(B,)`` (already scene-augmented)."""
        check_batch(batch)
        language = batch["language"] if "language" in batch else self.encode_language(batch["instruction"])
        results = self.run_stages(
            batch["points"],
            batch["colors"],
            batch.get("valid"),
            batch["proprio"],
            language,
            self.config.num_stages,
            self.in_hand_rig_pose(batch["pose"], generator),
            predict=False,
        )
        total, info = 0.0, {}
        for result in results:
            losses = self.stage_losses(result, batch["pose"], batch["open"], batch["collision"])
            for name, value in losses.items():
                info[f"stage{result.stage}/{name}"] = value.mean().detach()
                total = total + value.mean()
        info["loss"] = total.detach()
        return total, info

    # ----------------------------------------------------------------------------- acting
    @torch.no_grad()
    def act(
        self,
        points: Tensor,
        colors: Tensor,
        valid: Tensor | None,
        proprio: Tensor,
        instructions: list[str] | Tensor,
        num_stages: int | None = None,
        timings: dict | None = None,
    ) -> list[StageResult]:
        """Batched inference: each in-hand rig at the previous stage's prediction.

        ``instructions``: B strings, or their ``(B, L, D)`` embeddings."""
        n = num_stages or self.config.inference_stages
        if not 1 <= n <= self.config.num_stages:
            raise VIHEError(f"num_stages: this policy has {self.config.num_stages} trained stage(s); got {n}")
        language = instructions if torch.is_tensor(instructions) else self.encode_language(instructions)
        return self.run_stages(points, colors, valid, proprio, language, n, lambda s, prev: prev.pose, timings=timings)

    def reset(self) -> None:
        """Start a new episode: the decision count (the proprioception's time input) goes to 0."""
        self.decisions = 0

    @torch.no_grad()
    def predict(self, observation: Observation, instruction: str, step: int | None = None) -> Prediction:
        """Decide the next keyframe action for one observation (``step``: decisions made so far;
        default: those since :meth:`reset` made through :meth:`select_action`)."""
        step = self.decisions if step is None else step
        was_training = self.training
        self.eval()
        cfg = self.config
        points, colors = fuse_point_cloud(observation, cfg.data.cameras, cfg.workspace)
        if len(points) == 0:
            raise VIHEError("the observation has no point inside the workspace; check cameras and workspace bounds")
        keep = subsample_indices(len(points), cfg.data.max_points, torch.Generator().manual_seed(0))
        if keep is not None:  # the point density the policy was trained with
            points, colors = points[keep], colors[keep]
        device = self.device
        pts = torch.from_numpy(points)[None].to(device)
        cols = torch.from_numpy(colors)[None].to(device)
        proprio = proprioception(
            torch.tensor([observation.gripper_open]),
            torch.from_numpy(observation.gripper_joint_positions)[None],
            torch.tensor([step]),
            cfg.data.max_keyframe_steps,
        ).to(device)
        results = self.act(pts, cols, None, proprio, [instruction])
        self.train(was_training)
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

    def select_action(self, observation: Observation, instruction: str, step: int | None = None) -> Action:
        """The next keyframe action; counts one decision of the episode."""
        action = self.predict(observation, instruction, step).action
        self.decisions = (self.decisions if step is None else step) + 1
        return action

    # ------------------------------------------------------------------------ persistence
    def save_pretrained(self, directory: str | Path) -> None:
        """``model.safetensors`` + ``config.json`` into ``directory`` (each written atomically)."""
        from safetensors.torch import save

        from vihe.io import atomic_open

        directory = Path(directory)
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        with atomic_open(directory / "model.safetensors") as handle:
            handle.write(save(state, metadata={"format": "pt", "config": self.config.name}))
        save_json(self.config, directory / "config.json")

    @classmethod
    def from_pretrained(cls, path: str | Path, device=None, overrides: list[str] | None = None) -> VIHEPolicy:
        """Load a policy from a run folder (its latest checkpoint), a checkpoint folder, or a
        shipped one: ``pretrained`` (VIHE) or ``pretrained:<name>`` (e.g. ``pretrained:rvt``)."""
        from vihe.checkpoint import load_weights, resolve_checkpoint
        from vihe.policies.factory import resolve_policy_path

        directory = resolve_checkpoint(resolve_policy_path(path))
        config = load_saved_config(directory / "config.json", overrides)
        policy = cls(config)
        state = load_weights(directory / "model.safetensors")
        own = policy.state_dict()
        resized = [k for k, v in state.items() if k in own and own[k].shape != v.shape]
        if resized:
            k = resized[0]
            raise VIHEError(
                f"{directory / 'model.safetensors'}: {len(resized)} tensor(s) have other shapes than the config "
                f"builds ({k}: {tuple(state[k].shape)} stored, {tuple(own[k].shape)} expected); "
                "an override changed a size the weights were trained with"
            )
        missing, unexpected = policy.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise VIHEError(
                f"{directory / 'model.safetensors'}: weights do not match the config "
                f"(missing {missing[:3]}, unexpected {unexpected[:3]})"
            )
        policy.to(device or "cpu").eval()
        return policy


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
        "open": (B,),
        "collision": (B,),
    }
    for key, shape in expected.items():
        if key in batch and batch[key] is not None and tuple(batch[key].shape) != shape:
            raise ShapeError(f"batch {key}: expected {shape}, got {tuple(batch[key].shape)}")
