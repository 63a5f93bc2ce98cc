"""The VIHE policy: one stage loop for training and acting, decoding, and the user-facing interface.

``VIHEPolicy.forward(batch) -> (loss, info)`` trains; ``select_action`` / ``predict`` act. Both
go through :meth:`VIHEPolicy.run_stages`, which differs between them only in where each in-hand
rig is placed: at the ground truth plus a random perturbation (training,
:func:`vihe.data.augment.in_hand_rig_placement`) or at the previous stage's prediction (acting),
and, for the autoregressive rotation head, which classes its later axes are conditioned on.
Around it: observation -> inputs and outputs -> action in ``processor_vihe``, the targets and
losses in ``losses``, the network in ``modeling``, the heads in ``heads``. The file is longer
than the others because the stage loop and the per-stage geometry it needs read best together.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from vihe.checkpoint import load_weights, resolve_checkpoint, resolve_policy_path
from vihe.config import save_json
from vihe.data.augment import in_hand_rig_placement, own_prediction_placement
from vihe.data.observation import Observation
from vihe.errors import VIHEError
from vihe.geometry.cameras import OrthographicCameras
from vihe.geometry.se3 import (
    euler_to_matrix,
    make_transform,
    matrix_to_pose,
    pose_to_matrix,
    rotation_6d_to_matrix,
    span_bins_mean,
    span_bins_to_euler,
)
from vihe.language.encoders import EmbeddingCache, build_encoder
from vihe.policies.base import Action
from vihe.policies.registry import register_policy
from vihe.policies.vihe.autoregressive import jittered_classes
from vihe.policies.vihe.configuration import VIHEConfig, load_saved_config
from vihe.policies.vihe.ensemble import consensus, turn_poses, yaw_transforms
from vihe.policies.vihe.heads import (
    ActionHead,
    best_candidate_index,
    candidate_grid,
    crop_windows,
    location_weights,
    refine_candidate,
)
from vihe.policies.vihe.losses import check_batch, rotation_classes, stage_losses, stage_targets
from vihe.policies.vihe.modeling import (
    INPUT_CHANNELS,
    StageCache,
    VIHENetwork,
    patch_positions,
    rig_pose_features,
    stage_input,
)
from vihe.policies.vihe.processor_vihe import PROPRIO_TIME, Consensus, ModelInputs, Prediction, VIHEProcessor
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


def full_precision(device: torch.device):
    """Switch a surrounding autocast off (geometry, targets and decoding run in float32)."""
    return torch.autocast(device.type, enabled=False)


@register_policy("vihe")
class VIHEPolicy(nn.Module):
    """The VIHE network, its per-stage heads and the stage loop around the renderer (policy type
    ``vihe``; the RVT baseline is its one-stage configuration)."""

    def __init__(self, config: VIHEConfig, language: EmbeddingCache | None = None) -> None:
        super().__init__()
        self.config = config
        self.processor = VIHEProcessor(config)
        self.decisions = 0  # keyframe decisions since reset() (the proprioception's time input)
        self.workspace = Workspace(tuple(config.workspace))
        self.network = VIHENetwork(config)
        nb = round(360.0 / config.action.rotation_resolution_deg)
        net = config.network
        self.heads = nn.ModuleList(
            ActionHead(
                len(VIEW_NAMES),
                net.feature_channels,
                net.dim,
                net.head_hidden,
                nb,
                net.detach_heatmap_weights,
                net.head_input_norm,
                residual_rotation=config.continuous_rotation(stage),
                rotation_head=config.action.rotation_head,
                rotation_reader=net.rotation_reader,
                image_size=config.rig.image_size,
                window_size=net.rotation_window,
                window_channels=INPUT_CHANNELS + net.feature_channels,
                render_rotation_channels=INPUT_CHANNELS if stage > 0 and net.in_hand_rotation_from_renders else 0,
                reader_pool=net.rotation_reader_pool,
            )
            for stage in range(config.num_stages)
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

    def proprio_input(self, proprio: Tensor, gripper_pose: Tensor | None) -> Tensor:
        """The proprioception the network reads: ``proprio (B, 4)`` plus, with
        ``network.gripper_pose_input``, the current ``gripper_pose (B, 7)`` as rotation matrix and
        position in workspace units; without ``network.time_input`` the time entry is 0.
        ``-> (B, 4)`` or ``(B, 16)``."""
        if not self.config.network.time_input:
            proprio = torch.cat((proprio[:, :PROPRIO_TIME], torch.zeros_like(proprio[:, PROPRIO_TIME:])), -1)
        if not self.config.network.gripper_pose_input:
            return proprio
        if gripper_pose is None:
            raise VIHEError(
                "this policy reads the current gripper pose (network.gripper_pose_input): give gripper_pose"
            )
        if tuple(gripper_pose.shape) != (proprio.shape[0], 7):
            raise VIHEError(f"gripper_pose: expected ({proprio.shape[0]}, 7), got {tuple(gripper_pose.shape)}")
        center = torch.tensor(self.workspace.center, dtype=torch.float32, device=proprio.device)
        pose = rig_pose_features(pose_to_matrix(gripper_pose.float()), center, self.workspace.half_size)
        return torch.cat((proprio, pose.to(proprio.dtype)), -1)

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
        on_lap: Callable[[str], None] | None = None,
        target_position: Tensor | Callable[[int, float, Callable[[], Tensor]], Tensor] | None = None,
        rotation_condition: Callable[[int, Tensor], Tensor] | None = None,
    ) -> list[StageResult]:
        """Run stages ``0 .. num_stages - 1``.

        Args:
            points, colors: ``(B, N, 3)`` world-frame clouds; valid ``(B, N)`` or None.
            proprio: ``(B, P)`` (:meth:`proprio_input`); language: ``(B, L, D)`` instruction tokens.
            next_rig_pose: ``(stage, previous StageResult) -> (B, 7)`` where the rig of ``stage``
                (>= 1) is attached: the prediction when acting, a perturbed ground truth in training.
            predict: compute each stage's pose (argmax); training can skip it.
            target_position: ``(B, 3)`` the ground-truth position (training), where the heads pool
                their features under ``action.rotation_feature_weights=location`` and where the
                ``window`` rotation reader reads, or ``(stage, half_size, decoded) -> (B, 3)`` a
                position per stage (:meth:`reading_positions`), ``decoded()`` giving the stage's own
                decoded position ``(B, 3)`` on demand; acting uses each stage's decoded position.
            rotation_condition: ``(stage, R_reference (B, 3, 3)) -> (B, 2)`` int64, the x and y
                classes the autoregressive rotation head conditions on in training
                (:meth:`rotation_conditioning`); None: on its own argmax (acting).
            on_lap: called with ``"render"``, ``"network"`` and ``"head"`` as each part of a stage
                ends (benchmarks time the parts with it; the loop itself keeps no clock).
        """
        cfg, B = self.config, points.shape[0]
        p = cfg.network.patch_size
        cache, results = StageCache(), []
        center = torch.tensor(self.workspace.center, dtype=torch.float32, device=points.device)
        lap = on_lap or (lambda _part: None)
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
                    points.float(),
                    colors.float(),
                    cameras,
                    valid=valid,
                    splat_radius=cfg.rig.splat_radius,
                    cull=stage > 0,  # the cloud is cropped to the workspace: stage 0 sees all of it
                )
                T_xyz, xyz_half = T_world_rig, half  # the frame and scale of the xyz channels
                if cfg.network.xyz_frame == "world":
                    T_xyz, xyz_half = self.rig_frame(0, None, B)[0], self.workspace.half_size
                inputs = stage_input(
                    render.images,
                    render.mask,
                    torch.linalg.inv(T_xyz),
                    torch.full((B,), xyz_half, device=points.device),
                    cameras.far,
                )
                S = cfg.rig.image_size
                c = torch.arange(S // p, device=points.device, dtype=torch.float32) * p + (p - 1) / 2
                uv = torch.stack(torch.meshgrid(c, c, indexing="xy"), -1).reshape(1, 1, -1, 2).expand(B, 5, -1, 2)
                mid = ((cameras.near + cameras.far) / 2)[..., None].expand(B, 5, uv.shape[2])
                fallback = cameras.unproject(uv, mid)
                positions = patch_positions(render.xyz, render.mask, p, fallback, center, self.workspace.half_size)
            lap("render")
            rig = rig_pose_features(T_world_rig, center, self.workspace.half_size) if stage > 0 else None
            out = self.network.forward_stage(stage, inputs, positions, proprio, cache, language, rig)
            lap("network")
            weights, decoded, window = None, None, None
            at_location = cfg.action.rotation_feature_weights == "location"
            reads_window = cfg.network.rotation_reader == "window"
            if cfg.reads_at_position():
                with torch.no_grad(), full_precision(points.device):

                    def decode(stage=stage, heatmap=out["heatmap"], T=T_world_rig, half=half) -> Tensor:
                        return self.decode_position(stage, heatmap.float(), T, half)

                    where = target_position(stage, half, decode) if callable(target_position) else target_position
                    if where is None:
                        where = decoded = decode()
                    action = cfg.action
                    if at_location:
                        weights = location_weights(cameras, where, action.heatmap_sigma, action.heatmap_truncate)
                    window_at = where
                    if reads_window and stage > 0 and cfg.network.rotation_window_centre == "rig":
                        # where the rig is attached (the previous answer acting, the perturbed truth
                        # training), not where this stage decodes the target
                        window_at = rig_pose[:, :3]
                    uv, depth = cameras.project(window_at[:, None].float())
                    seen = cameras.in_view(uv, depth)[..., 0]  # (B, V)
            if reads_window:
                # The views' input channels and decoder features around the position: the
                # features carry the gradient, the renders what the object looks like there.
                source = torch.cat((inputs.to(out["features"].dtype), out["features"]), 2)
                window = crop_windows(source, uv[:, :, 0], seen, cfg.network.rotation_window)
            with full_precision(points.device):
                R_ref = self.reference_rotation(stage, rig_pose, B)
            condition = None
            if rotation_condition is not None:
                with torch.no_grad(), full_precision(points.device):
                    condition = rotation_condition(stage, R_ref)
            logits = self.heads[stage](out["heatmap"], out["features"], out["pooled"], weights, condition, window)
            with full_precision(points.device):
                result = StageResult(stage, cameras, render, T_world_rig, half, R_ref, out["heatmap"].float(), logits)
                if predict:
                    result.pose = self.stage_pose(result, decoded)
            lap("head")
            results.append(result)
        return results

    @torch.no_grad()
    def decode_position(self, stage: int, heatmap: Tensor, T_world_rig: Tensor, half_size: float) -> Tensor:
        """A stage's translation heatmaps ``(B, V, S, S)`` as world positions ``(B, 3)``."""
        placement, r = self.placement(stage), self.candidate_resolution()
        idx = best_candidate_index(heatmap, placement, r)
        if self.config.action.translation_decoding == "local_mean":
            unit = refine_candidate(heatmap, placement, r, idx)
        else:
            unit = candidate_grid(r, heatmap.device)[idx]
        local = unit * half_size
        return (T_world_rig[:, :3, :3] @ local[..., None]).squeeze(-1) + T_world_rig[:, :3, 3]

    @torch.no_grad()
    def stage_pose(self, result: StageResult, position: Tensor | None = None) -> Tensor:
        """Decode a stage's heads into world poses ``(B, 7)`` (``position (B, 3)``: its already
        decoded translation, else decoded here)."""
        T = result.T_world_rig
        if position is None:
            position = self.decode_position(result.stage, result.heatmap, T, result.half_size)
        R = result.R_reference @ self.stage_correction(result).to(T.device)
        return matrix_to_pose(make_transform(R, position))

    def stage_correction(self, result: StageResult) -> Tensor:
        """A stage's rotation relative to its ``R_reference``, ``(B, 3, 3)``: its head's 6D output
        at stages with a continuous rotation head, else its classes (:meth:`stage_rotation`)."""
        if self.config.continuous_rotation(result.stage):
            return rotation_6d_to_matrix(result.logits["rotation_6d"].float())
        return euler_to_matrix(self.stage_rotation(result))

    def stage_rotation(self, result: StageResult) -> Tensor:
        """A stage's rotation classes as extrinsic xyz Euler angles ``(B, 3)`` (radians) relative to
        its ``R_reference``: the argmax at stage 0 (and for absolute stages), the circular mean of
        the class distribution for relative stages unless ``action.refinement_rotation_decoding``
        says ``argmax``. With ``action.rotation_head=autoregressive`` the logits of y and z are
        already those given the argmax of the axes before (the head decodes in order), so the
        argmax here is that sequential decoding and the mean is each axis's given those classes."""
        action = self.config.action
        logits = result.logits["rotation"]
        relative = result.stage > 0 and action.relative_refinement
        span = self.config.rotation_span_deg(result.stage)
        if relative and action.refinement_rotation_decoding == "mean":
            return span_bins_mean(logits.float(), span)
        return span_bins_to_euler(logits.argmax(-1), logits.shape[-1], span)

    # --------------------------------------------------------------------------- training
    def encode_language(self, instructions: list[str]) -> Tensor:
        return self.language.get(list(instructions)).to(self.device)

    def in_hand_rig_pose(self, gt_pose: Tensor, generator: torch.Generator | None) -> Callable:
        """Training placement: ground truth plus a random SE(3) perturbation per stage
        (:func:`vihe.data.augment.in_hand_rig_placement` with this config's settings); with
        ``augmentation.in_hand_own_prediction`` some samples' rigs at the previous stage's decoded
        pose instead (:func:`vihe.data.augment.own_prediction_placement`; the previous
        ``StageResult`` must carry its ``pose``: :meth:`forward` decodes every stage then)."""
        aug = self.config.augmentation
        place = in_hand_rig_placement(
            gt_pose,
            generator,
            enabled=aug.in_hand,
            translation=tuple(aug.in_hand_translation),
            rotation_deg=tuple(aug.in_hand_rotation_deg),
            distribution=aug.in_hand_rotation_distribution,
            frame=aug.in_hand_rotation_frame,
        )
        if aug.in_hand_own_prediction <= 0:
            return place
        return own_prediction_placement(place, aug.in_hand_own_prediction, generator)

    def reading_positions(self, position: Tensor, generator: torch.Generator | None) -> Tensor | Callable:
        """Where training's rotation heads read (:meth:`run_stages`' ``target_position``): the true
        ``position (B, 3)``, or with ``augmentation.position_jitter`` a callable giving each stage
        the truth moved by a normal of that std per axis times the stage's half size, and with
        ``augmentation.position_own_prediction`` each sample's own decoded position instead with
        that probability per stage (drawn after the jitter's noise)."""
        aug = self.config.augmentation
        jitter, own = aug.position_jitter, aug.position_own_prediction
        if jitter == 0 and own == 0:
            return position

        def at(stage: int, half: float, decoded: Callable[[], Tensor]) -> Tensor:
            where = position
            if jitter:
                noise = torch.randn(position.shape, generator=generator).to(position.device)  # CPU generator
                where = where + noise * (jitter * half)
            if own:
                chosen = (torch.rand(position.shape[0], generator=generator) < own).to(position.device)
                where = torch.where(chosen[:, None], decoded().to(where.dtype), where)
            return where

        return at

    def rotation_conditioning(
        self, gt_pose: Tensor, generator: torch.Generator | None
    ) -> Callable[[int, Tensor], Tensor] | None:
        """Training's ``rotation_condition`` for :meth:`run_stages` under
        ``action.rotation_head=autoregressive`` (None for the independent head): at each stage the
        ground truth ``gt_pose (B, 7)``'s x and y classes relative to the stage's reference (its
        rotation targets), shifted by up to ``action.rotation_conditioning_jitter`` classes drawn
        with ``generator`` (:func:`~vihe.policies.vihe.autoregressive.jittered_classes`)."""
        action = self.config.action
        if action.rotation_head != "autoregressive":
            return None
        n_bins = round(360.0 / action.rotation_resolution_deg)

        def condition(stage: int, R_reference: Tensor) -> Tensor:
            classes = rotation_classes(self.config, stage, R_reference, gt_pose)[:, :2]
            wrap = self.config.rotation_span_deg(stage) >= 360.0
            return jittered_classes(classes, action.rotation_conditioning_jitter, n_bins, wrap, generator)

        return condition

    def stage_targets(self, result: StageResult, gt_pose: Tensor) -> dict[str, Tensor]:
        """Training targets of one stage (:func:`vihe.policies.vihe.losses.stage_targets`)."""
        return stage_targets(self.config, result, gt_pose)

    def stage_losses(
        self, result: StageResult, gt_pose: Tensor, gt_open: Tensor, gt_collision: Tensor
    ) -> dict[str, Tensor]:
        """Per-sample losses of one stage, each ``(B,)``."""
        return stage_losses(self.config, result, gt_pose, gt_open, gt_collision)

    def forward(self, batch: dict, generator: torch.Generator | None = None) -> tuple[Tensor, dict]:
        """Training loss over all stages. ``batch``: points, colors, valid, proprio, instruction,
        pose ``(B, 7)``, open ``(B,)``, collision ``(B,)``, gripper_pose ``(B, 7)`` (the start
        frame's, read with ``network.gripper_pose_input``), all already scene-augmented."""
        check_batch(batch)
        language = batch["language"] if "language" in batch else self.encode_language(batch["instruction"])
        results = self.run_stages(
            batch["points"],
            batch["colors"],
            batch.get("valid"),
            self.proprio_input(batch["proprio"], batch.get("gripper_pose")),
            language,
            self.config.num_stages,
            self.in_hand_rig_pose(batch["pose"], generator),
            predict=self.config.augmentation.in_hand_own_prediction > 0,  # rigs at own predictions need them
            target_position=self.reading_positions(batch["pose"][:, :3], generator),
            rotation_condition=self.rotation_conditioning(batch["pose"], generator),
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
        on_lap: Callable[[str], None] | None = None,
        gripper_pose: Tensor | None = None,
    ) -> list[StageResult]:
        """Batched inference: each in-hand rig at the previous stage's prediction.

        ``proprio (B, 4)``; ``instructions``: B strings, or their ``(B, L, D)`` embeddings;
        ``gripper_pose (B, 7)``: the current gripper pose (needed with ``network.gripper_pose_input``)."""
        n = num_stages or self.config.inference_stages
        if not 1 <= n <= self.config.num_stages:
            raise VIHEError(f"num_stages: this policy has {self.config.num_stages} trained stage(s); got {n}")
        language = instructions if torch.is_tensor(instructions) else self.encode_language(instructions)
        proprio = self.proprio_input(proprio, gripper_pose)
        return self.run_stages(points, colors, valid, proprio, language, n, lambda s, prev: prev.pose, on_lap=on_lap)

    def act_on(self, inputs: ModelInputs, num_stages: int | None = None) -> list[StageResult]:
        """:meth:`act` on the inputs the processor made."""
        i = inputs
        return self.act(
            i.points, i.colors, i.valid, i.proprio, i.instructions, num_stages=num_stages, gripper_pose=i.gripper_pose
        )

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
        inputs = self.processor.preprocess(observation, instruction, step, self.device)
        results = self.act_on(inputs)
        ensemble = self.consensus_of_turns(inputs, results[-1]) if self.config.action.test_time_yaws_deg else None
        prediction = self.processor.postprocess(results, ensemble)
        self.train(was_training)
        return prediction

    @torch.no_grad()
    def turned_consensus(
        self,
        points: Tensor,
        colors: Tensor,
        valid: Tensor | None,
        proprio: Tensor,
        instructions: list[str] | Tensor,
        gripper_pose: Tensor | None,
        answer: StageResult,
    ) -> tuple[Tensor, Tensor, Tensor, dict]:
        """:meth:`consensus_of_turns` for batched callers holding the inputs of :meth:`act`:
        returns ``pose (B, 7)``, open and collision probabilities ``(B,)`` and the detail."""
        inputs = ModelInputs(points, colors, proprio, instructions, gripper_pose=gripper_pose, valid=valid)
        out = self.consensus_of_turns(inputs, answer)
        return out.pose, out.open, out.collision, out.detail

    @torch.no_grad()
    def consensus_of_turns(self, inputs: ModelInputs, answer: StageResult) -> Consensus:
        """Decide again on each scene turned about the vertical axis through ``answer``'s
        position by each of ``action.test_time_yaws_deg`` and take the consensus of ``answer``
        and the turned decisions turned back (:mod:`.ensemble`). ``inputs``: ``B`` scenes,
        ``answer`` the last stage of their unturned decision."""
        yaws = self.config.action.test_time_yaws_deg
        B, K = inputs.points.shape[0], len(yaws)
        T = torch.stack([yaw_transforms(p, yaws) for p in answer.pose[:, :3]])  # (B, K, 4, 4)
        if not torch.is_tensor(inputs.instructions):  # encoded once, not once per turn
            inputs = dataclasses.replace(inputs, instructions=self.encode_language(list(inputs.instructions)))
        last = self.act_on(self.processor.turn(inputs, T), num_stages=answer.stage + 1)[-1]
        back = turn_poses(last.pose, torch.linalg.inv(T.flatten(0, 1))).view(B, K, 7)
        poses = torch.cat((answer.pose[:, None].float(), back), 1)  # (B, K + 1, 7)
        probs = {
            k: torch.cat((answer.logits[k][:, None], last.logits[k].view(B, K, -1)), 1).float().softmax(-1)[..., 1]
            for k in ("open", "collision")
        }
        out_pose, out_open, out_collision = [], [], []
        detail = {"yaws_deg": [], "poses": [], "averaged": []}
        for b in range(B):
            pose, open_p, collision_p, used = consensus(poses[b], probs["open"][b], probs["collision"][b])
            out_pose.append(pose)
            out_open.append(open_p)
            out_collision.append(collision_p)
            detail["yaws_deg"].append([0.0, *yaws])
            detail["poses"].append(poses[b].cpu().numpy())
            detail["averaged"].append(used.cpu().numpy())
        return Consensus(torch.stack(out_pose), torch.tensor(out_open), torch.tensor(out_collision), detail)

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
