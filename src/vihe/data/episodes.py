"""The episode interface and finding episodes of either on-disk format: RLBench (PerAct) and
vihe's native format (``docs/EPISODE_FORMAT.md``)."""

from __future__ import annotations

import json
import re
from abc import ABC, abstractmethod
from pathlib import Path
from typing import ClassVar

import numpy as np

from vihe.data.observation import CameraObservation, LowDimState, Observation
from vihe.errors import ConfigError, EpisodeFormatError
from vihe.geometry.cameras import PinholeCamera


class Episode(ABC):
    """One recorded demonstration folder, whatever its format; what the data pipeline and the
    commands read. A format names the file that makes a folder one of its episodes
    (:attr:`marker`) and reads the rest; ``states[t]`` is a :class:`LowDimState` per frame."""

    marker: ClassVar[str]  # the file that makes a folder an episode of this format
    format_name: ClassVar[str]  # how messages name the format: "RLBench", "vihe"
    kind: ClassVar[str]  # how errors name such a folder: "an RLBench episode folder"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise EpisodeFormatError(f"{self.path}: episode folder not found")
        if not self.marker_file.is_file():
            raise EpisodeFormatError(f"{self.path}: no {self.marker}; not {self.kind}")

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r})"

    @property
    def marker_file(self) -> Path:
        """The file that makes the folder an episode; its change invalidates caches of it."""
        return self.path / self.marker

    @property
    def settings(self) -> dict:
        """Config settings the episode declares (``{"workspace": [...], "data.cameras": [...]}``);
        none unless the format records them."""
        return {}

    # -- metadata
    @property
    @abstractmethod
    def states(self) -> list[LowDimState]: ...

    @property
    def num_frames(self) -> int:
        return len(self.states)

    @property
    @abstractmethod
    def instructions(self) -> list[str]: ...

    @property
    @abstractmethod
    def variation(self) -> int | None: ...

    @property
    @abstractmethod
    def cameras(self) -> tuple[str, ...]: ...

    @property
    @abstractmethod
    def keyframes(self) -> list[int]:
        """Recorded, or found with the default thresholds."""

    def keyframes_with(self, stopping_delta: float = 0.1, stopped_buffer: int = 4) -> list[int]:
        """The keyframes found with these thresholds where the format finds them from the gripper
        and the joint velocities (RLBench, as PerAct does); a format that stores the ones found
        when it was recorded (vihe's native episodes: they include the expert's planned stops)
        returns those, whatever the thresholds."""
        return self.keyframes

    # -- per frame
    @abstractmethod
    def has_images(self, frame: int) -> bool: ...

    def _check(self, camera: str, frame: int) -> None:
        if camera not in self.cameras:
            raise EpisodeFormatError(
                f"{self.path}: unknown camera {camera!r}; this episode has {', '.join(self.cameras) or 'none'}"
            )
        if not 0 <= frame < self.num_frames:
            raise EpisodeFormatError(f"{self.path}: frame {frame} out of range (0..{self.num_frames - 1})")

    @abstractmethod
    def camera(self, name: str, frame: int, size: tuple[int, int] | None = None) -> PinholeCamera:
        """The camera of ``name`` at ``frame``; ``size`` (H, W), where known, saves reading it."""

    @abstractmethod
    def rgb(self, name: str, frame: int) -> np.ndarray:
        """``(H, W, 3)`` uint8."""

    @abstractmethod
    def depth(self, name: str, frame: int, camera: PinholeCamera | None = None) -> np.ndarray:
        """``(H, W)`` float32 metres."""

    @abstractmethod
    def camera_view(self, name: str, frame: int, with_masks: bool = False) -> CameraObservation:
        """Camera ``name``'s images and calibration at ``frame``."""

    def observation(self, frame: int, cameras: tuple[str, ...] | None = None, with_masks: bool = False) -> Observation:
        """The recorded frame as the policy sees it: ``cameras`` (default: all the episode has)
        and the robot's state."""
        cameras = self.cameras if cameras is None else tuple(cameras)
        views = {name: self.camera_view(name, frame, with_masks) for name in cameras}
        return Observation.from_state(views, self.states[frame])

    def _summary(self) -> dict:
        """What every format's :meth:`describe` starts with (keyframes: :attr:`keyframes`)."""
        return {
            "path": str(self.path),
            "frames": self.num_frames,
            "keyframes": self.keyframes,
            "instructions": self.instructions,
            "variation": self.variation,
        }

    @abstractmethod
    def describe(self) -> dict:
        """Summary for ``vihe inspect --json``."""


def episode_formats() -> tuple[type[Episode], ...]:
    """The on-disk formats, in the order a folder is tried (the readers import this module)."""
    from vihe.data.native import NativeEpisode
    from vihe.data.rlbench import RLBenchEpisode

    return (RLBenchEpisode, NativeEpisode)


def episode_keyframes(episode: Episode, stopping_delta: float = 0.1, stopped_buffer: int = 4) -> list[int]:
    """The keyframes of ``episode``: found with these thresholds where the format finds them, else
    the recorded ones (:meth:`Episode.keyframes_with`)."""
    return episode.keyframes_with(stopping_delta, stopped_buffer)


def open_episode(path: str | Path) -> Episode:
    """An :class:`RLBenchEpisode` or a :class:`NativeEpisode`, by the file the folder holds."""
    path = Path(path)
    formats = episode_formats()
    for cls in formats:
        if (path / cls.marker).is_file():
            return cls(path)
    if not path.is_dir():
        raise EpisodeFormatError(f"{path}: episode folder not found")
    either = " nor ".join(f"{cls.marker} ({cls.format_name})" for cls in formats)
    raise EpisodeFormatError(f"{path}: neither {either}; not an episode folder")


def _order(path: Path) -> tuple:
    match = re.search(r"(\d+)$", path.name)
    return (str(path.parent), int(match.group(1)) if match else -1, path.name)


def find_episodes(path: str | Path) -> list[Episode]:
    """Every episode under ``path`` (an episode, a task or a dataset folder), in either format."""
    path = Path(path)
    if not path.exists():
        raise EpisodeFormatError(f"{path}: no such file or folder")
    if not path.is_dir():
        raise EpisodeFormatError(f"{path}: expected a folder")
    markers = [cls.marker for cls in episode_formats()]
    if any((path / m).is_file() for m in markers):
        return [open_episode(path)]
    found = sorted({p.parent for m in markers for p in path.rglob(m)}, key=_order)
    if not found:
        raise EpisodeFormatError(f"{path}: no episodes found (no {' or '.join(markers)} below it)")
    return [open_episode(p) for p in found]


def declared_settings(paths) -> list[str]:
    """The config settings (``key=value``, JSON values) the episodes under ``paths`` declare.

    A native episode written from a simulator records its scene's workspace and cameras
    (``episode.json``'s ``settings``), so training on it needs no ``--set`` for them; RLBench
    episodes declare nothing (the presets are RLBench's). Episodes that declare different values
    for the same key are an error naming both.
    """
    settings: dict[str, tuple] = {}
    for path in paths:
        for episode in find_episodes(path):
            for key, value in episode.settings.items():
                if key in settings and settings[key][0] != value:
                    raise ConfigError(
                        f"{key}: the episodes disagree ({settings[key][1]} declares {json.dumps(settings[key][0])}, "
                        f"{episode.path} declares {json.dumps(value)}); train on them separately or set {key} "
                        "explicitly"
                    )
                settings.setdefault(key, (value, episode.path))
    return [f"{key}={json.dumps(value)}" for key, (value, _) in settings.items()]
