"""A picture of one prediction: every view of every stage with its heatmap, the predicted point
(green circle) and, when the episode has one, the recorded next keyframe (blue cross)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

PEAK_CONTRAST = 10.0
"""A view's heatmap is drawn at full strength only where its probability reaches this many times
the uniform ``1 / (H * W)``: scaling by each view's own maximum would paint a flat (uncertain)
heatmap as red as a confident one."""


def overlay_heatmap(rgb: np.ndarray, heat: np.ndarray) -> np.ndarray:
    """Blend a view's heatmap probabilities ``heat`` (H, W), summing to 1, onto its RGB tile
    (H, W, 3) uint8 in red: full red at the peak when the peak is at least :data:`PEAK_CONTRAST`
    times uniform, proportionally fainter when the view is less certain."""
    floor = PEAK_CONTRAST / heat.size
    h = heat / max(float(heat.max()), floor)
    out = rgb.astype(np.float32) * (1 - 0.6 * h[..., None])
    out[..., 0] += 255 * 0.6 * h
    return np.clip(out, 0, 255).astype(np.uint8)


@dataclass
class PredictionSheet:
    image: object  # PIL.Image
    prediction: object  # vihe.policies.vihe.policy.Prediction
    target_pose: np.ndarray | None  # (7,) the recorded next keyframe's gripper pose
    instruction: str

    def save(self, path: str | Path) -> None:
        from vihe.io import atomic_open

        with atomic_open(path) as handle:
            self.image.save(handle, format="PNG")

    def summary(self) -> dict:
        a = self.prediction.action
        return {
            "pose": a.pose.tolist(),
            "gripper_open": a.gripper_open,
            "collision_avoidance": a.collision_avoidance,
            "stage_poses": [p.tolist() for p in self.prediction.stage_poses],
            "target_pose": None if self.target_pose is None else np.asarray(self.target_pose).tolist(),
        }


def prediction_sheet(policy, episode, frame: int, instruction: str | None = None, tile: int = 220) -> PredictionSheet:
    """Predict at ``frame`` of ``episode`` (either format) and draw the stages."""
    from vihe.data.episodes import episode_keyframes
    from vihe.data.samples import decision_step
    from vihe.errors import VIHEError

    if not 0 <= frame < episode.num_frames:
        raise VIHEError(f"frame {frame}: {episode.path} has frames 0..{episode.num_frames - 1}", param="frame")
    cfg = policy.config
    observation = episode.observation(frame, cameras=tuple(cfg.data.cameras))
    keyframes = episode_keyframes(episode, cfg.data.stopping_delta, cfg.data.stopped_buffer)
    step, next_keyframe = decision_step(keyframes, frame)
    target = None if next_keyframe is None else episode.states[next_keyframe].gripper_pose
    return observation_sheet(
        policy, observation, instruction or episode.instructions[0], step, target, f"frame {frame}", tile
    )


def observation_sheet(
    policy, observation, instruction: str, step: int = 0, target=None, label: str = "", tile: int = 220
) -> PredictionSheet:
    """Predict on ``observation`` (a :class:`~vihe.data.observation.Observation`, e.g. a simulator's)
    at decision ``step`` and draw the stages; ``target``: a ``(7,)`` gripper pose to mark, if any."""
    import torch
    from PIL import Image, ImageDraw

    from vihe.rendering.contact_sheet import contact_sheet

    prediction = policy.predict(observation, instruction, step=step)

    def to_px(uv, v, scale):
        return (uv[0, v, 0].cpu().numpy() + 0.5) * scale

    rows, names = [], []
    for result, heat, views in zip(prediction.stages, prediction.heatmaps, prediction.views):
        pose = torch.as_tensor(prediction.stage_poses[result.stage], dtype=torch.float32, device=policy.device)[
            None, None, :3
        ]
        uv, _ = result.cameras.project(pose)
        gt_uv = None
        if target is not None:
            gt_uv, _ = result.cameras.project(
                torch.as_tensor(target[:3], dtype=torch.float32, device=policy.device)[None, None]
            )
        row = []
        scale = tile / views.shape[-1]
        for v in range(views.shape[0]):
            rgb = (np.clip(views[v, 0:3].transpose(1, 2, 0), 0, 1) * 255).astype(np.uint8)
            image = Image.fromarray(overlay_heatmap(rgb, heat[v])).resize((tile, tile), Image.NEAREST)
            draw = ImageDraw.Draw(image)
            px, py = to_px(uv, v, scale)
            draw.ellipse((px - 6, py - 6, px + 6, py + 6), outline=(0, 255, 0), width=2)
            if gt_uv is not None:
                gx, gy = to_px(gt_uv, v, scale)
                draw.line((gx - 6, gy, gx + 6, gy), fill=(0, 120, 255), width=2)
                draw.line((gx, gy - 6, gx, gy + 6), fill=(0, 120, 255), width=2)
            row.append(np.asarray(image))
        rows.append(row)
        names.append(f"stage {result.stage}")
    a = prediction.action
    from vihe.geometry.se3 import quat_to_euler

    euler = np.degrees(quat_to_euler(torch.as_tensor(np.asarray(a.quaternion, np.float64))).numpy())
    title = (
        f"{instruction!r} {label}: xyz {np.round(a.position, 3).tolist()} euler {np.round(euler).astype(int).tolist()} "
        f"open={a.gripper_open} collision_avoidance={a.collision_avoidance} "
        "(green: prediction, blue cross: recorded keyframe)"
    )
    sheet = contact_sheet(rows, list(prediction.stages[0].cameras.names), names, title)
    return PredictionSheet(sheet, prediction, target, instruction)
