"""vihe's native episode format (simulation demonstrations), read through the same interface as
:class:`vihe.data.rlbench.RLBenchEpisode`, so every command that reads RLBench episodes reads it.

One episode folder::

    episode<N>/
      episode.json        format, task, seed, instructions, variation, keyframes, settings (config
                          values the scene implies: workspace, cameras), the frames that have
                          images, and per frame: gripper pose (xyzw), gripper open, finger
                          joints, arm joints and velocities, ignore_collisions; per rendered frame
                          and camera: intrinsics, extrinsics (camera-to-world), near, far, size
      {camera}_rgb/<t>.png    uint8 RGB, only at the rendered frames
      {camera}_depth/<t>.npy  float32 metres, NaN where there is no reading

The schema, versioned, is documented in ``docs/EPISODE_FORMAT.md``.

Low-dimensional data covers every control step (for keyframe discovery); images only the frames
training and evaluation need. Keyframes found when the episode was recorded are stored
(:attr:`NativeEpisode.keyframes`); no thresholds apply when reading.
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path

import numpy as np
from PIL import Image

from vihe.data.observation import CameraObservation, Observation
from vihe.data.rlbench import LowDimState
from vihe.errors import EpisodeFormatError
from vihe.geometry.cameras import PinholeCamera

EPISODE_FILE = "episode.json"
FORMAT = "vihe-episode"
VERSION = 1


class NativeEpisode:
    """A native episode folder (see the module docstring)."""

    marker = EPISODE_FILE

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not (self.path / EPISODE_FILE).is_file():
            raise EpisodeFormatError(f"{self.path}: no {EPISODE_FILE}; not a vihe episode folder")

    def __repr__(self) -> str:
        return f"NativeEpisode({str(self.path)!r})"

    @property
    def marker_file(self) -> Path:
        return self.path / EPISODE_FILE

    @property
    def settings(self) -> dict:
        """Config settings the episode declares (``{"workspace": [...], "data.cameras": [...]}``)."""
        return dict(self.meta.get("settings", {}))

    @cached_property
    def meta(self) -> dict:
        path = self.marker_file
        try:
            meta = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise EpisodeFormatError(f"{path}: not valid JSON ({exc})") from exc
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
            raise EpisodeFormatError(f"{path}: format {found!r}, expected {FORMAT!r}")
        if not isinstance(meta.get("version"), int) or not 1 <= meta["version"] <= VERSION:
            raise EpisodeFormatError(
                f"{path}: version {meta.get('version')!r}; this vihe reads versions 1..{VERSION} (upgrade vihe?)"
            )
        for key in ("frames", "instructions", "keyframes", "rendered", "cameras", "camera_params"):
            if key not in meta:
                raise EpisodeFormatError(f"{path}: missing key {key!r}")
        return meta

    @cached_property
    def states(self) -> list[LowDimState]:
        f = self.meta["frames"]
        n = len(f["gripper_pose"])
        try:
            return [
                LowDimState(
                    gripper_pose=np.asarray(f["gripper_pose"][t], np.float64),
                    gripper_open=float(f["gripper_open"][t]),
                    gripper_joint_positions=np.asarray(f["gripper_joint_positions"][t], np.float64),
                    joint_positions=np.asarray(f["joint_positions"][t], np.float64),
                    joint_velocities=np.asarray(f["joint_velocities"][t], np.float64),
                    ignore_collisions=float(f["ignore_collisions"][t]),
                    misc={},
                )
                for t in range(n)
            ]
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise EpisodeFormatError(f"{self.marker_file}: bad per-frame data ({exc!r})") from exc

    @property
    def num_frames(self) -> int:
        return len(self.states)

    @property
    def instructions(self) -> list[str]:
        return list(self.meta["instructions"])

    @property
    def variation(self) -> int | None:
        return self.meta.get("variation")

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.meta["cameras"])

    @property
    def keyframes(self) -> list[int]:
        return list(self.meta["keyframes"])

    def has_images(self, frame: int) -> bool:
        return str(frame) in self.meta["camera_params"]

    def _check(self, camera: str, frame: int) -> None:
        if camera not in self.cameras:
            raise EpisodeFormatError(
                f"{self.path}: unknown camera {camera!r}; this episode has {', '.join(self.cameras)}"
            )
        if not 0 <= frame < self.num_frames:
            raise EpisodeFormatError(f"{self.path}: frame {frame} out of range (0..{self.num_frames - 1})")
        if str(frame) not in self.meta["camera_params"]:
            raise EpisodeFormatError(
                f"{self.path}: frame {frame} has no images (rendered frames: "
                f"{', '.join(map(str, self.meta['rendered']))})"
            )

    def camera(self, name: str, frame: int, size: tuple[int, int] | None = None) -> PinholeCamera:
        self._check(name, frame)
        p = self.meta["camera_params"][str(frame)][name]
        return PinholeCamera(
            np.asarray(p["intrinsics"], np.float64),
            np.asarray(p["extrinsics"], np.float64),
            float(p["near"]),
            float(p["far"]),
            int(p["height"]),
            int(p["width"]),
        )

    def rgb(self, name: str, frame: int) -> np.ndarray:
        self._check(name, frame)
        path = self.path / f"{name}_rgb" / f"{frame}.png"
        if not path.is_file():
            raise EpisodeFormatError(f"{path}: image not found")
        try:
            with Image.open(path) as image:
                return np.asarray(image.convert("RGB"))
        except Exception as exc:
            raise EpisodeFormatError(f"{path}: cannot decode the PNG ({exc})") from exc

    def depth(self, name: str, frame: int, camera: PinholeCamera | None = None) -> np.ndarray:
        self._check(name, frame)
        path = self.path / f"{name}_depth" / f"{frame}.npy"
        if not path.is_file():
            raise EpisodeFormatError(f"{path}: depth not found")
        try:
            depth = np.load(path, allow_pickle=False)
        except Exception as exc:
            raise EpisodeFormatError(f"{path}: cannot read ({exc})") from exc
        camera = camera or self.camera(name, frame)
        if depth.shape != (camera.height, camera.width):
            raise EpisodeFormatError(f"{path}: shape {depth.shape}, expected ({camera.height}, {camera.width})")
        return depth.astype(np.float32)

    def observation(self, frame: int, cameras: tuple[str, ...] | None = None, with_masks: bool = False) -> Observation:
        cameras = self.cameras if cameras is None else tuple(cameras)
        views = {}
        for name in cameras:
            camera = self.camera(name, frame)
            views[name] = CameraObservation(
                rgb=self.rgb(name, frame), depth=self.depth(name, frame, camera), camera=camera, name=name
            )
        s = self.states[frame]
        return Observation.from_state(views, s)

    def describe(self) -> dict:
        """Summary for ``vihe inspect --json``."""
        rendered = self.meta["rendered"]
        return {
            "path": str(self.path),
            "frames": self.num_frames,
            "keyframes": self.keyframes,
            "instructions": self.instructions,
            "variation": self.variation,
            "task": self.meta.get("task"),
            "seed": self.meta.get("seed"),
            "rendered_frames": rendered,
            "cameras": {name: self.camera(name, rendered[0]).to_dict() for name in self.cameras} if rendered else {},
        }


def write_episode(
    path: str | Path,
    *,
    task: str,
    seed: int,
    instructions: list[str],
    frames: dict,
    keyframes: list[int],
    observations: dict[int, Observation],
    variation: int = 0,
    settings: dict | None = None,
    extra: dict | None = None,
) -> Path:
    """Write a native episode atomically from whole arrays (:class:`vihe.data.recording.EpisodeWriter`
    records one frame at a time; this calls it).

    ``frames``: per-frame lists ``gripper_pose, gripper_open, gripper_joint_positions,
    joint_positions, joint_velocities, ignore_collisions``; ``observations``: frame -> the
    rendered :class:`Observation`; ``settings``: config settings the scene implies (workspace,
    cameras: see :func:`vihe.data.episodes.declared_settings`).
    """
    from vihe.data.recording import EpisodeWriter

    n = len(frames["gripper_pose"])
    for key in ("gripper_open", "gripper_joint_positions", "joint_positions", "joint_velocities", "ignore_collisions"):
        if len(frames[key]) != n:
            raise EpisodeFormatError(f"write_episode: frames[{key!r}] has {len(frames[key])} entries, expected {n}")
    if not observations:
        raise EpisodeFormatError("write_episode: no rendered observation")
    if not keyframes:
        raise EpisodeFormatError("write_episode: no keyframe")
    marked = set(keyframes)
    with EpisodeWriter(
        path, task=task, instructions=instructions, seed=seed, variation=variation, settings=settings, extra=extra
    ) as writer:
        for t in range(n):
            writer.add_frame(
                frames["gripper_pose"][t],
                frames["gripper_open"][t],
                observations[t].cameras if t in observations else None,
                gripper_joint_positions=frames["gripper_joint_positions"][t],
                joint_positions=frames["joint_positions"][t],
                joint_velocities=frames["joint_velocities"][t],
                ignore_collisions=frames["ignore_collisions"][t],
                keyframe=t in marked,
            )
    return path
