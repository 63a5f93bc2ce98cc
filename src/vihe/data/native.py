"""vihe's native episode format (simulation demonstrations), read through the episode interface
(:class:`vihe.data.episodes.Episode`) as RLBench's is, so every command that reads RLBench episodes
reads it. :func:`vihe.data.recording.write_episode` and ``EpisodeWriter`` write it.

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

import numpy as np
from PIL import Image

from vihe.data.episode_schema import validate_episode_meta
from vihe.data.episodes import Episode
from vihe.data.observation import CameraObservation, LowDimState
from vihe.errors import EpisodeFormatError
from vihe.geometry.cameras import PinholeCamera

EPISODE_FILE = "episode.json"
FORMAT = "vihe-episode"
VERSION = 1


class NativeEpisode(Episode):
    """A native episode folder (see the module docstring)."""

    marker = EPISODE_FILE
    format_name = "vihe"
    kind = "a vihe episode folder"

    @property
    def settings(self) -> dict:
        """Config settings the episode declares (``{"workspace": [...], "data.cameras": [...]}``)."""
        return dict(self.meta.get("settings", {}))

    @cached_property
    def meta(self) -> dict:
        """``episode.json``, checked against the schema (:mod:`vihe.data.episode_schema`)."""
        path = self.marker_file
        try:
            meta = json.loads(path.read_bytes())
        except RecursionError:  # "[[[[..." deeper than the decoder's recursion limit
            raise EpisodeFormatError(f"{path}: not valid JSON (nested too deeply)") from None
        except ValueError as exc:  # JSONDecodeError, or bytes that are not UTF-8/16/32 text
            raise EpisodeFormatError(f"{path}: not valid JSON ({str(exc)[:200]})") from exc
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
            raise EpisodeFormatError(f"{path}: format {repr(found)[:60]}, expected {FORMAT!r}")
        version = meta.get("version")
        if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= VERSION:
            raise EpisodeFormatError(
                f"{path}: version {repr(version)[:60]}; this vihe reads versions 1..{VERSION} (upgrade vihe?)"
            )
        validate_episode_meta(meta, path)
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
        super()._check(camera, frame)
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

    def camera_view(self, name: str, frame: int, with_masks: bool = False) -> CameraObservation:
        """No masks are recorded: ``with_masks`` gives none."""
        camera = self.camera(name, frame)
        return CameraObservation(
            rgb=self.rgb(name, frame), depth=self.depth(name, frame, camera), camera=camera, name=name
        )

    def describe(self) -> dict:
        """Summary for ``vihe inspect --json``."""
        rendered = self.meta["rendered"]
        return {
            **self._summary(),
            "task": self.meta.get("task"),
            "seed": self.meta.get("seed"),
            "rendered_frames": rendered,
            "cameras": {name: self.camera(name, rendered[0]).to_dict() for name in self.cameras} if rendered else {},
        }
