"""Reader for RLBench demonstrations in PerAct's on-disk format (no RLBench, PyRep or CoppeliaSim).

Layout of one episode folder::

    episode<N>/
      low_dim_obs.pkl              pickled rlbench.demo.Demo of Observation objects
      variation_descriptions.pkl   list of instruction strings
      variation_number.pkl         int (optional; else taken from a variation<N> folder name)
      {camera}_rgb/<t>.png         uint8 RGB
      {camera}_depth/<t>.png       RGB-coded depth: d = (R*65536 + G*256 + B) / (2^24 - 1),
                                   metres = near + d * (far - near), near/far from misc
      {camera}_mask/<t>.png        RGB-coded object handles (optional)

Episodes are found under ``<task>/all_variations/episodes/`` and ``<task>/variation<N>/episodes/``.
"""

from __future__ import annotations

import re
from functools import cached_property
from pathlib import Path

import numpy as np
from PIL import Image

from vihe.data.episodes import Episode
from vihe.data.keyframes import discover_keyframes
from vihe.data.observation import CameraObservation, LowDimState
from vihe.data.safe_pickle import PickledDemo, PickledObservation, load_pickle, load_plain_pickle
from vihe.errors import EpisodeFormatError
from vihe.geometry.cameras import PinholeCamera

KNOWN_CAMERAS = ("front", "left_shoulder", "right_shoulder", "overhead", "wrist")
DEPTH_SCALE = float(2**24 - 1)
LOW_DIM_FILE = "low_dim_obs.pkl"


def _field(record: PickledObservation, name: str, source: str, frame: int, shape: tuple[int, ...] | None):
    if name not in record.__dict__ or record.__dict__[name] is None:
        raise EpisodeFormatError(f"{source}: observation {frame} has no field {name!r}")
    value = record.__dict__[name]
    if shape is None:
        return value
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape:
        raise EpisodeFormatError(
            f"{source}: observation {frame} field {name!r}: expected shape {shape}, got {array.shape}"
        )
    return array


def _low_dim_states(demo: object, source: str) -> list[LowDimState]:
    if isinstance(demo, PickledDemo):
        observations = demo.__dict__.get("_observations")
    elif isinstance(demo, list):  # some tools pickle the bare list of observations
        observations = demo
    else:
        raise EpisodeFormatError(f"{source}: expected an rlbench Demo, got {type(demo).__name__}")
    if not isinstance(observations, list) or not observations:
        raise EpisodeFormatError(f"{source}: the demo holds no observations")
    states = []
    for t, obs in enumerate(observations):
        if not isinstance(obs, PickledObservation):
            raise EpisodeFormatError(f"{source}: observation {t} is a {type(obs).__name__}, not an rlbench Observation")
        misc = _field(obs, "misc", source, t, None)
        if not isinstance(misc, dict):
            raise EpisodeFormatError(f"{source}: observation {t} field 'misc': expected a dict")
        states.append(
            LowDimState(
                gripper_pose=_field(obs, "gripper_pose", source, t, (7,)),
                gripper_open=float(_field(obs, "gripper_open", source, t, ())),
                gripper_joint_positions=_field(obs, "gripper_joint_positions", source, t, (2,)),
                joint_positions=np.asarray(_field(obs, "joint_positions", source, t, None), np.float64),
                joint_velocities=np.asarray(_field(obs, "joint_velocities", source, t, None), np.float64),
                ignore_collisions=float(np.asarray(obs.__dict__.get("ignore_collisions", 0.0) or 0.0)),
                misc=misc,
            )
        )
    return states


def _read_png(path: Path, mode: str) -> np.ndarray:
    if not path.is_file():
        raise EpisodeFormatError(f"{path}: image not found")
    try:
        with Image.open(path) as image:
            image.load()
            if image.mode != mode:
                image = image.convert(mode)
            return np.asarray(image)
    except EpisodeFormatError:
        raise
    except Exception as exc:  # PIL raises OSError, SyntaxError, ValueError for broken files
        raise EpisodeFormatError(f"{path}: cannot decode the PNG ({exc})") from exc


def decode_depth(rgb_coded: np.ndarray, near: float, far: float) -> np.ndarray:
    """RLBench's RGB-coded depth PNG to metres. ``(H, W, 3) uint8 -> (H, W) float32``."""
    rgb = rgb_coded.astype(np.int64)
    normalised = (rgb[..., 0] * 65536 + rgb[..., 1] * 256 + rgb[..., 2]) / DEPTH_SCALE
    return (near + normalised * (far - near)).astype(np.float32)


def decode_mask(rgb_coded: np.ndarray) -> np.ndarray:
    """RLBench's RGB-coded object handles to an int32 handle image. ``(H, W, 3) -> (H, W)``."""
    rgb = rgb_coded.astype(np.int32)
    return rgb[..., 0] + rgb[..., 1] * 256 + rgb[..., 2] * 65536


class RLBenchEpisode(Episode):
    """One demonstration folder. Images are decoded on demand; the pickles once. RLBench episodes
    declare no config settings (the presets are RLBench's) and find their keyframes."""

    marker = LOW_DIM_FILE
    format_name = "RLBench"
    kind = "an RLBench episode folder"

    def has_images(self, frame: int) -> bool:
        return 0 <= frame < self.num_frames

    # -- metadata
    @cached_property
    def states(self) -> list[LowDimState]:
        source = self.path / LOW_DIM_FILE
        return _low_dim_states(load_pickle(source), str(source))

    @cached_property
    def instructions(self) -> list[str]:
        path = self.path / "variation_descriptions.pkl"
        descriptions = load_plain_pickle(path)
        if not isinstance(descriptions, (list, tuple)) or not all(isinstance(d, str) for d in descriptions):
            raise EpisodeFormatError(f"{path}: expected a list of instruction strings")
        if not descriptions:
            raise EpisodeFormatError(f"{path}: the list of instructions is empty")
        return list(descriptions)

    @cached_property
    def variation(self) -> int | None:
        path = self.path / "variation_number.pkl"
        if path.is_file():
            value = load_plain_pickle(path)
            try:
                return int(value)
            except (TypeError, ValueError):
                raise EpisodeFormatError(f"{path}: expected an integer, got {type(value).__name__}") from None
        for parent in self.path.parents:
            match = re.fullmatch(r"variation(\d+)", parent.name)
            if match:
                return int(match.group(1))
        return None

    @cached_property
    def cameras(self) -> tuple[str, ...]:
        """Cameras that have both an rgb and a depth folder, in RLBench's usual order first."""
        found = [d.name[: -len("_rgb")] for d in self.path.iterdir() if d.is_dir() and d.name.endswith("_rgb")]
        found = [c for c in found if (self.path / f"{c}_depth").is_dir()]
        order = {name: i for i, name in enumerate(KNOWN_CAMERAS)}
        return tuple(sorted(found, key=lambda c: (order.get(c, len(order)), c)))

    @cached_property
    def keyframes(self) -> list[int]:
        return self.find_keyframes()

    def keyframes_with(self, stopping_delta: float = 0.1, stopped_buffer: int = 4) -> list[int]:
        return self.find_keyframes(stopping_delta, stopped_buffer)

    def find_keyframes(self, stopping_delta: float = 0.1, stopped_buffer: int = 4) -> list[int]:
        """PerAct's keyframe discovery on the gripper and the joint velocities."""
        states = self.states
        velocities = np.stack([s.joint_velocities for s in states])
        return discover_keyframes(
            np.array([s.gripper_open for s in states]), velocities, stopping_delta, stopped_buffer
        )

    # -- per frame
    def camera(self, name: str, frame: int, size: tuple[int, int] | None = None) -> PinholeCamera:
        """The camera of ``name`` at ``frame``; ``size`` (H, W) saves reading the PNG header."""
        self._check(name, frame)
        misc = self.states[frame].misc
        keys = {k: f"{name}_camera_{k}" for k in ("extrinsics", "intrinsics", "near", "far")}
        missing = [key for key in keys.values() if key not in misc]
        if missing:
            raise EpisodeFormatError(f"{self.path / LOW_DIM_FILE}: observation {frame} misc lacks {', '.join(missing)}")
        height, width = size if size is not None else self.image_size(name, frame)
        try:
            return PinholeCamera(
                intrinsics=np.asarray(misc[keys["intrinsics"]], np.float64),
                extrinsics=np.asarray(misc[keys["extrinsics"]], np.float64),
                near=float(misc[keys["near"]]),
                far=float(misc[keys["far"]]),
                height=height,
                width=width,
            )
        except ValueError as exc:
            raise EpisodeFormatError(f"{self.path / LOW_DIM_FILE}: observation {frame} camera {name!r}: {exc}") from exc

    def image_size(self, name: str, frame: int) -> tuple[int, int]:
        path = self.path / f"{name}_rgb" / f"{frame}.png"
        if not path.is_file():
            raise EpisodeFormatError(f"{path}: image not found")
        try:
            with Image.open(path) as image:
                return image.height, image.width
        except Exception as exc:
            raise EpisodeFormatError(f"{path}: cannot read the PNG ({exc})") from exc

    def rgb(self, name: str, frame: int) -> np.ndarray:
        self._check(name, frame)
        return _read_png(self.path / f"{name}_rgb" / f"{frame}.png", "RGB")

    def depth(self, name: str, frame: int, camera: PinholeCamera | None = None) -> np.ndarray:
        camera = camera if camera is not None else self.camera(name, frame)
        path = self.path / f"{name}_depth" / f"{frame}.png"
        coded = _read_png(path, "RGB")
        if coded.shape[:2] != (camera.height, camera.width):
            raise EpisodeFormatError(
                f"{path}: size {coded.shape[1]}x{coded.shape[0]} does not match the rgb image's "
                f"{camera.width}x{camera.height}"
            )
        return decode_depth(coded, camera.near, camera.far)

    def mask(self, name: str, frame: int) -> np.ndarray | None:
        """``(H, W)`` int32 object handles, or None when the episode has no masks."""
        self._check(name, frame)
        path = self.path / f"{name}_mask" / f"{frame}.png"
        if not path.parent.is_dir():
            return None
        return decode_mask(_read_png(path, "RGB"))

    def camera_view(self, name: str, frame: int, with_masks: bool = False) -> CameraObservation:
        rgb = self.rgb(name, frame)
        camera = self.camera(name, frame, size=rgb.shape[:2])
        mask = self.mask(name, frame) if with_masks else None
        if mask is not None and mask.shape != rgb.shape[:2]:
            raise EpisodeFormatError(
                f"{self.path / f'{name}_mask' / f'{frame}.png'}: size {mask.shape[::-1]} does not match the rgb image's"
            )
        depth = self.depth(name, frame, camera)
        return CameraObservation(rgb=rgb, depth=depth, camera=camera, mask=mask, name=name)

    def describe(self) -> dict:
        """Summary for ``vihe inspect --json`` (keyframes found with the default thresholds)."""
        return {**self._summary(), "cameras": {name: self.camera(name, 0).to_dict() for name in self.cameras}}
