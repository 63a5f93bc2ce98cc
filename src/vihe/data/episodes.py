"""The episode interface and finding episodes of either on-disk format: RLBench (PerAct) and
vihe's native format (``docs/EPISODE_FORMAT.md``)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from vihe.data.native import EPISODE_FILE, NativeEpisode
from vihe.data.rlbench import LOW_DIM_FILE, RLBenchEpisode
from vihe.errors import ConfigError, EpisodeFormatError

MARKERS = {LOW_DIM_FILE: RLBenchEpisode, EPISODE_FILE: NativeEpisode}


@runtime_checkable
class Episode(Protocol):
    """One recorded demonstration, whatever its format; what the data pipeline and the
    commands read. ``states[t]`` is a :class:`~vihe.data.rlbench.LowDimState` per frame."""

    path: Path

    @property
    def marker_file(self) -> Path: ...  # the file that makes the folder an episode
    @property
    def settings(self) -> dict: ...  # config settings the episode declares (may be empty)
    @property
    def states(self) -> list: ...
    @property
    def num_frames(self) -> int: ...
    @property
    def instructions(self) -> list[str]: ...
    @property
    def variation(self) -> int | None: ...
    @property
    def cameras(self) -> tuple[str, ...]: ...
    @property
    def keyframes(self) -> list[int]: ...  # recorded, or found with the default thresholds
    def has_images(self, frame: int) -> bool: ...
    def rgb(self, name: str, frame: int) -> np.ndarray: ...
    def observation(self, frame: int, cameras: tuple[str, ...] | None = None): ...
    def describe(self) -> dict: ...  # summary for ``vihe inspect --json``


@runtime_checkable
class FindsKeyframes(Protocol):
    """A format that records no keyframes and finds them from the gripper and the joint
    velocities, with thresholds (RLBench, as PerAct does). vihe's native episodes store the ones
    found when they were recorded (which include the expert's planned stops) and take none."""

    def find_keyframes(self, stopping_delta: float = 0.1, stopped_buffer: int = 4) -> list[int]: ...


def episode_keyframes(episode: Episode, stopping_delta: float = 0.1, stopped_buffer: int = 4) -> list[int]:
    """The keyframes of ``episode``: found with these thresholds where the format finds them
    (:class:`FindsKeyframes`), else the recorded ones."""
    if isinstance(episode, FindsKeyframes):
        return episode.find_keyframes(stopping_delta, stopped_buffer)
    return episode.keyframes


def open_episode(path: str | Path) -> Episode:
    """An :class:`RLBenchEpisode` or a :class:`NativeEpisode`, by the file the folder holds."""
    path = Path(path)
    for marker, cls in MARKERS.items():
        if (path / marker).is_file():
            return cls(path)
    if not path.is_dir():
        raise EpisodeFormatError(f"{path}: episode folder not found")
    raise EpisodeFormatError(
        f"{path}: neither {LOW_DIM_FILE} (RLBench) nor {EPISODE_FILE} (vihe); not an episode folder"
    )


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
    if any((path / m).is_file() for m in MARKERS):
        return [open_episode(path)]
    found = sorted({p.parent for m in MARKERS for p in path.rglob(m)}, key=_order)
    if not found:
        raise EpisodeFormatError(f"{path}: no episodes found (no {LOW_DIM_FILE} or {EPISODE_FILE} below it)")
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
