"""What the viewer shows, as plain arrays: an episode's cloud, trajectory and keyframes, and with a
policy each stage's rig, rendered views with heatmaps, candidate scores and predicted pose.

Nothing here draws: :mod:`vihe.viewer.draw` puts these arrays into a viser scene, so the content
is testable without a browser and the same for the live viewer and the ``--html`` file.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from vihe.data.episodes import Episode, episode_keyframes
from vihe.data.pointcloud import DEFAULT_BOUNDS, DEFAULT_CAMERAS, fuse_point_cloud
from vihe.data.samples import decision_step
from vihe.errors import VIHEError
from vihe.evaluation.prediction_sheet import overlay_heatmap
from vihe.geometry.se3 import quat_angle
from vihe.policies.vihe.processor_vihe import subsample_indices

# Candidates drawn per stage: the best-scoring ones (a full 36^3 grid would hide the scene).
MAX_CANDIDATES = 400
NOT_STAGED = "the viewer shows a VIHE policy's stages; name a run, a checkpoint folder or a shipped policy"
CANDIDATE_FRACTION = 0.3  # of the best score: weaker ones (where only some views agree) are left out


@dataclass
class StageView:
    """One stage of one decision.

    Attributes:
        T_world_rig: ``(4, 4)`` the stage's rig frame; half_size: its cube's half side (metres).
        T_world_cam: ``(V, 4, 4)`` its orthographic cameras; half_extent, near, far: ``(V,)``.
        views: ``(V, S, S, 3)`` uint8, the rendered colours with the translation heatmap in red.
        candidates: ``(K, 3)`` world points of the best-scoring translation candidates; scores ``(K,)``
            in [0, 1] (relative to the best); spacing: the candidate grid's step (metres).
        pose: ``(7,)`` the stage's predicted pose (xyz + xyzw); open, collision: its decisions.
        error_cm, error_deg: against the recorded next keyframe (None without one).
    """

    stage: int
    T_world_rig: np.ndarray
    half_size: float
    T_world_cam: np.ndarray
    half_extent: np.ndarray
    near: np.ndarray
    far: np.ndarray
    view_names: tuple[str, ...]
    placement: str
    views: np.ndarray
    candidates: np.ndarray
    scores: np.ndarray
    spacing: float
    pose: np.ndarray
    open: bool
    collision: bool
    error_cm: float | None = None
    error_deg: float | None = None


@dataclass
class FrameView:
    """One frame: the fused cloud, the gripper, the decision's target and the stages.

    Attributes:
        points: ``(N, 3)`` float32 world frame; colors: ``(N, 3)`` uint8.
        gripper_pose: ``(7,)`` the recorded gripper pose at this frame.
        target_keyframe / target_pose: the next keyframe and its recorded pose (None at the last).
        step: keyframe decisions before this frame (the policy's time input).
    """

    frame: int
    points: np.ndarray
    colors: np.ndarray
    gripper_pose: np.ndarray
    target_keyframe: int | None
    target_pose: np.ndarray | None
    step: int
    stages: list[StageView] = field(default_factory=list)


@dataclass
class EpisodeView:
    """The episode-wide content and the frames the viewer steps through.

    Attributes:
        bounds: the workspace ``(x0, y0, z0, x1, y1, z1)``; cameras: those fused into the cloud.
        trajectory: ``(T, 3)`` gripper positions of every frame; keyframes and their poses ``(K, 7)``.
        frames: the frames offered (with images): frame 0 and every keyframe by default.
    """

    path: Path
    instruction: str
    bounds: tuple[float, ...]
    cameras: tuple[str, ...]
    trajectory: np.ndarray
    keyframes: list[int]
    keyframe_poses: np.ndarray
    frames: list[int]
    policy_name: str | None = None


class SceneBuilder:
    """Builds :class:`EpisodeView` and, frame by frame, :class:`FrameView` for one episode and an
    optional policy (a :class:`~vihe.policies.vihe.policy.VIHEPolicy`). The policy decides the
    cameras and the workspace (what it was trained to see); without one the episode's declared
    settings do, else RLBench's."""

    def __init__(
        self,
        episode: Episode,
        policy=None,
        policy_name: str | None = None,
        frames: str | list[int] = "keyframes",
        max_points: int = 60_000,
        also: int | None = None,
    ) -> None:
        """``frames``: ``"keyframes"`` (frame 0 and every keyframe), ``"all"`` or a list; ``also``:
        one more frame to offer (where a viewer starts)."""
        self.episode, self.policy, self.max_points = episode, policy, max_points
        declared = episode.settings
        if policy is not None and not hasattr(policy, "run_stages"):
            raise VIHEError(f"{policy_name or type(policy).__name__}: {NOT_STAGED}")
        if policy is not None:
            cfg = policy.config
            cameras, bounds = tuple(cfg.data.cameras), tuple(cfg.workspace)
            missing = [c for c in cameras if c not in episode.cameras]
            if missing:
                raise VIHEError(
                    f"{policy_name or 'the policy'} fuses the cameras {', '.join(cameras)}; {episode.path} has no "
                    f"{', '.join(missing)} (its cameras: {', '.join(episode.cameras)})"
                )
            self.keyframes = episode_keyframes(episode, cfg.data.stopping_delta, cfg.data.stopped_buffer)
        else:
            cameras = tuple(c for c in declared.get("data.cameras") or DEFAULT_CAMERAS if c in episode.cameras)
            cameras = cameras or tuple(episode.cameras)
            bounds = tuple(declared.get("workspace") or DEFAULT_BOUNDS)
            self.keyframes = list(episode.keyframes)
        self.cameras, self.bounds = cameras, bounds
        self.view = EpisodeView(
            path=episode.path,
            instruction=episode.instructions[0],
            bounds=bounds,
            cameras=cameras,
            trajectory=np.asarray([s.gripper_pose[:3] for s in episode.states], np.float32),
            keyframes=self.keyframes,
            keyframe_poses=np.asarray([episode.states[k].gripper_pose for k in self.keyframes], np.float64).reshape(
                -1, 7
            ),
            frames=self._frames(frames, also),
            policy_name=policy_name,
        )
        self._cache: dict[int, FrameView] = {}

    def _frames(self, frames: str | list[int], also: int | None) -> list[int]:
        n = self.episode.num_frames
        named = {"all": range(n), "keyframes": {0, *self.keyframes}}.get(frames) if isinstance(frames, str) else ()
        asked = ([] if isinstance(frames, str) else list(frames)) + ([] if also is None else [also])
        bad = [f for f in asked if not 0 <= f < n]
        if bad:
            raise VIHEError(f"frame {bad[0]}: {self.episode.path} has frames 0..{n - 1}")
        no_images = [f for f in asked if not self.episode.has_images(f)]
        if no_images:
            raise VIHEError(f"frame {no_images[0]}: {self.episode.path} stores no images for it")
        offered = sorted(f for f in {*named, *asked} if self.episode.has_images(f))
        if not offered:
            raise VIHEError(f"{self.episode.path}: none of the frames asked for has images")
        return offered

    def frame(self, frame: int) -> FrameView:
        """The content of ``frame`` (computed once, then cached)."""
        if frame not in self._cache:
            self._cache[frame] = self._build(frame)
        return self._cache[frame]

    def _build(self, frame: int) -> FrameView:
        episode = self.episode
        observation = episode.observation(frame, self.cameras)
        median = self.policy.config.data.depth_median if self.policy is not None else 0  # as the policy fuses
        points, colors = fuse_point_cloud(observation, self.cameras, self.bounds, median)
        keep = subsample_indices(len(points), self.max_points, torch.Generator().manual_seed(0))
        shown_points, shown_colors = (points, colors) if keep is None else (points[keep], colors[keep])
        step, target = decision_step(self.keyframes, frame)
        view = FrameView(
            frame=frame,
            points=shown_points.astype(np.float32),
            colors=(np.clip(shown_colors, 0, 1) * 255).astype(np.uint8),
            gripper_pose=np.asarray(episode.states[frame].gripper_pose, np.float64),
            target_keyframe=target,
            target_pose=None if target is None else np.asarray(episode.states[target].gripper_pose, np.float64),
            step=step,
        )
        if self.policy is not None:
            if len(points) == 0:
                raise VIHEError(f"frame {frame} of {episode.path}: no point inside the policy's workspace")
            # The cloud just fused, handed over as a point request: the processor then crops and
            # subsamples exactly what it would have fused itself, without fusing it again.
            fused = replace(observation, points=points, colors=(np.clip(colors, 0, 1) * 255).round().astype(np.uint8))
            prediction = self.policy.predict(fused, self.view.instruction, step=step)
            view.stages = [
                self._stage(result, heat, views, view.target_pose)
                for result, heat, views in zip(prediction.stages, prediction.heatmaps, prediction.views)
            ]
        return view

    def _stage(self, result, heat: np.ndarray, images: np.ndarray, target_pose: np.ndarray | None) -> StageView:
        """``heat``: the stage's ``(V, S, S)`` heatmap probabilities, ``images`` its ``(V, 7, S, S)``
        renders (the :class:`Prediction`'s)."""
        from vihe.policies.vihe.heads import candidate_grid, candidate_scores

        policy = self.policy
        placement = policy.placement(result.stage)
        cams = result.cameras
        mask = result.render.mask[0].cpu().numpy()
        views = []
        for v in range(images.shape[0]):
            rgb = (np.clip(images[v, 0:3].transpose(1, 2, 0), 0, 1) * 255).astype(np.uint8)
            rgb[~mask[v]] = 40  # empty pixels dark, so the views read as images, not as white boxes
            views.append(overlay_heatmap(rgb, heat[v]))
        r = policy.candidate_resolution()
        scores = candidate_scores(result.heatmap[:1], placement, r)[0].cpu().numpy()  # (r, r, r) over x, y, z
        grid = candidate_grid(r).numpy()
        best = float(scores.max())
        order = np.argsort(scores.ravel())[::-1][:MAX_CANDIDATES]
        order = order[scores.ravel()[order] >= CANDIDATE_FRACTION * best]
        ix, iy, iz = np.unravel_index(order, scores.shape)
        local = np.stack((grid[ix], grid[iy], grid[iz]), -1) * result.half_size
        T = result.T_world_rig[0].cpu().numpy().astype(np.float64)
        pose = result.pose[0].cpu().numpy().astype(np.float64)
        stage = StageView(
            stage=result.stage,
            T_world_rig=T,
            half_size=float(result.half_size),
            T_world_cam=cams.T_world_cam[0].cpu().numpy().astype(np.float64),
            half_extent=cams.half_extent[0].cpu().numpy(),
            near=cams.near[0].cpu().numpy(),
            far=cams.far[0].cpu().numpy(),
            view_names=tuple(cams.names),
            placement=placement,
            views=np.stack(views),
            candidates=(local @ T[:3, :3].T + T[:3, 3]).astype(np.float32),
            scores=(scores.ravel()[order] / max(best, 1e-12)).astype(np.float32),
            spacing=2 * float(result.half_size) / r,
            pose=pose,
            open=bool(result.logits["open"][0].argmax() == 1),
            collision=bool(result.logits["collision"][0].argmax() == 1),
        )
        if target_pose is not None:
            stage.error_cm = float(np.linalg.norm(pose[:3] - target_pose[:3]) * 100)
            stage.error_deg = float(
                np.rad2deg(quat_angle(torch.from_numpy(pose[3:]), torch.from_numpy(target_pose[3:].copy())))
            )
        return stage
