"""Episodes for the readers' tests and fuzzing: a tiny valid native episode, and Hypothesis
strategies that mutate its ``episode.json`` (a value replaced by a random JSON value, NaN, huge
integers and path-like strings included; a key dropped or added; the text truncated; random
bytes), with the verdict the reader gives each (``valid`` or the key path that refused it).
Shared by ``tests/data`` and ``python -m benchmarks.fuzz_episodes``; needs ``hypothesis`` (the
dev extra)."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

from vihe.data.native import NativeEpisode
from vihe.data.observation import CameraObservation
from vihe.data.recording import PER_FRAME, EpisodeWriter
from vihe.errors import EpisodeFormatError
from vihe.geometry.cameras import PinholeCamera


def write_tiny_episode(path: str | Path, cameras: tuple[str, ...] = ("front", "wrist"), frames: int = 3) -> Path:
    """A valid native episode of ``frames`` frames, 4x4 images of ``cameras`` at frames 0 and 2."""
    K = [[4.0, 0.0, 2.0], [0.0, 4.0, 2.0], [0.0, 0.0, 1.0]]
    T = np.eye(4)
    T[2, 3] = 1.0
    view = CameraObservation(
        rgb=np.full((4, 4, 3), 120, np.uint8),
        depth=np.full((4, 4), 0.8, np.float32),
        camera=PinholeCamera(np.asarray(K), T, 0.01, 3.0, 4, 4),
    )
    with EpisodeWriter(path, task="tiny", instructions=["open the drawer", "pull it"]) as writer:
        for t in range(frames):
            writer.add_frame(
                [0.1 * t, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0],
                1.0 if t < 2 else 0.0,
                {name: view for name in cameras} if t % 2 == 0 else None,
                joint_positions=[0.0] * 7,
                joint_velocities=[0.0] * 7,
                keyframe=t in (1, frames - 1),
            )
    return Path(path)


def read_episode(folder: Path) -> None:
    """Everything a command reads of an episode: metadata, states, every camera of every rendered frame."""
    episode = NativeEpisode(folder)
    episode.describe()
    _ = episode.states, episode.keyframes, episode.instructions, episode.variation, episode.settings
    for frame in episode.meta["rendered"]:
        episode.observation(frame)


_KEY = re.compile(r"episode\.json: (\S+): ")
_KNOWN = {"intrinsics", "extrinsics", "near", "far", "height", "width", *PER_FRAME, "ignore_collisions"}


def _group(key: str) -> str:
    """A key path as a count's label: indices, frame numbers and camera names (any other key) dropped."""
    parts = [p for p in re.split(r"[.\[\]]+", key) if p]
    known = [p for p in parts[1:] if p in _KNOWN]
    return ".".join([parts[0], *known]) if parts else key


def verdict(folder: Path) -> str:
    """``"valid"``, or what refused the file: the key path of a schema error, grouped (``frames.gripper_pose``,
    ``camera_params.near``), else the kind of message (``not valid JSON``). Raises anything else."""
    try:
        read_episode(folder)
    except EpisodeFormatError as exc:
        message = str(exc)
        if not message.startswith(str(folder)):
            raise AssertionError(f"the error does not name the episode: {message}") from exc
        match = _KEY.search(message)
        if match:
            return _group(match.group(1))
        rest = message[len(str(folder)) :].lstrip("/").split(": ", 1)[-1]
        if rest.startswith(("format ", "version ")):
            return rest.split()[0]
        return re.split(r"[\d'(\[{]", rest, maxsplit=1)[0].strip() or "other"
    return "valid"


# -- mutations
def _paths(value, prefix=()) -> list[tuple]:
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, (*prefix, i))
    return out


def _set(doc, path: tuple, value):
    if not path:
        return value
    parent = doc
    for part in path[:-1]:
        parent = parent[part]
    parent[path[-1]] = value
    return doc


def _drop(doc, path: tuple):
    if not path:
        return doc
    parent = doc
    for part in path[:-1]:
        parent = parent[part]
    del parent[path[-1]]
    return doc


_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.integers(min_value=-3, max_value=8),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(["../../x/front", "/abs/path", "..", ".hidden", "front", "0", "NaN"]),
)
json_values = st.recursive(
    _scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=10,
)


@st.composite
def mutated_episode(draw, base: dict) -> bytes:
    """The bytes of a mutated ``episode.json`` (``base``: a valid one, parsed)."""
    kind = draw(st.sampled_from(["set", "set", "set", "drop", "add", "truncate", "bytes", "nest"]))
    doc = copy.deepcopy(base)
    paths = _paths(doc)
    if kind == "bytes":
        return draw(st.binary(max_size=200))
    if kind == "nest":
        depth = draw(st.integers(1, 200_000))
        return (
            ("[" * depth).encode()
            if draw(st.booleans())
            else json.dumps({**doc, "settings": 0})
            .replace('"settings": 0', '"settings": ' + "[" * depth + "]" * depth)
            .encode()
        )
    if kind == "set":
        doc = _set(doc, draw(st.sampled_from(paths)), draw(json_values))
    elif kind == "drop":
        doc = _drop(doc, draw(st.sampled_from(paths[1:])))
    elif kind == "add":
        dicts = [p for p in paths if isinstance(_get(doc, p), dict)]
        doc = _set(doc, (*draw(st.sampled_from(dicts)), draw(st.text(max_size=8))), draw(json_values))
    text = json.dumps(doc)
    if kind == "truncate":
        text = text[: draw(st.integers(0, len(text) - 1))]
    return text.encode()


def _get(doc, path):
    for part in path:
        doc = doc[part]
    return doc
