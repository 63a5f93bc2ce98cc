"""Finding episodes of either on-disk format: RLBench (PerAct) and vihe's native format."""

from __future__ import annotations

import re
from pathlib import Path

from vihe.data.native import EPISODE_FILE, NativeEpisode
from vihe.data.rlbench import LOW_DIM_FILE, RLBenchEpisode
from vihe.errors import EpisodeFormatError

MARKERS = {LOW_DIM_FILE: RLBenchEpisode, EPISODE_FILE: NativeEpisode}


def open_episode(path: str | Path):
    """An :class:`RLBenchEpisode` or a :class:`NativeEpisode`, by the file the folder holds."""
    path = Path(path)
    for marker, cls in MARKERS.items():
        if (path / marker).is_file():
            return cls(path)
    if not path.is_dir():
        raise EpisodeFormatError(f"{path}: episode folder not found")
    raise EpisodeFormatError(f"{path}: neither {LOW_DIM_FILE} (RLBench) nor {EPISODE_FILE} (vihe); not an episode folder")


def _order(path: Path) -> tuple:
    match = re.search(r"(\d+)$", path.name)
    return (str(path.parent), int(match.group(1)) if match else -1, path.name)


def find_episodes(path: str | Path) -> list:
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
