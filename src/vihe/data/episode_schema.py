"""The one schema of a native ``episode.json`` (``docs/EPISODE_FORMAT.md``), checked where the file is
read (:class:`vihe.data.native.NativeEpisode`) and before it is written
(:class:`vihe.data.recording.EpisodeWriter`).

:data:`EPISODE_SCHEMA` (JSON Schema, Draft 2020-12, validated with ``jsonschema``) states the keys,
types and array shapes; :func:`validate_episode_meta` adds what a schema cannot say: every per-frame
list has one entry per frame, keyframes and rendered frames lie inside the episode, every camera
has parameters at every rendered frame, camera names are plain identifiers (they become folder
names: :func:`check_camera_name`) and no number is NaN or infinite. Errors name the file, the key
path (``frames.gripper_pose[3]``) and what was expected.
"""

from __future__ import annotations

import math
import re
from functools import cache

from vihe.errors import EpisodeFormatError

CAMERA_NAME = re.compile(r"(?!.*\.\.)[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")
"""A camera name: a letter, digit or ``_`` then up to 63 of those, ``.`` or ``-``, never ``..``.
It names the folders ``<camera>_rgb`` and ``<camera>_depth`` inside the episode, so a name can
never reach outside it (no ``/``, no leading ``.``, no ``..``)."""

CAMERA_NAME_RULE = "letters, digits, '_', '.', '-' (1-64 characters, not starting with '.' or '-', no '..')"

QUATERNION_TOLERANCE = 1e-2
"""How far from 1 the norm of a recorded gripper quaternion may be (float32 storage is far closer)."""

_NUMBER = {"type": "number"}
_FRAME_INDEX = {"type": "integer", "minimum": 0}


def _vector(length: int | None = None) -> dict:
    schema = {"type": "array", "items": _NUMBER}
    if length is not None:
        schema |= {"minItems": length, "maxItems": length}
    return schema


def _matrix(size: int) -> dict:
    return {"type": "array", "items": _vector(size), "minItems": size, "maxItems": size}


_CAMERA = {
    "type": "object",
    "required": ["intrinsics", "extrinsics", "near", "far", "height", "width"],
    "properties": {
        "intrinsics": _matrix(3),
        "extrinsics": _matrix(4),
        "near": {"type": "number", "minimum": 0},
        "far": {"type": "number", "exclusiveMinimum": 0},
        "height": {"type": "integer", "minimum": 1},
        "width": {"type": "integer", "minimum": 1},
    },
}

EPISODE_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "vihe native episode.json, version 1",
    "type": "object",
    "required": ["format", "version", "frames", "instructions", "keyframes", "rendered", "cameras", "camera_params"],
    "properties": {
        "format": {"const": "vihe-episode"},
        "version": {"type": "integer", "minimum": 1},
        "task": {"type": "string"},
        "seed": {"type": "integer"},
        "variation": {"type": ["integer", "null"]},
        "instructions": {"type": "array", "minItems": 1, "items": {"type": "string", "minLength": 1}},
        "cameras": {
            "type": "array",
            "minItems": 1,
            "uniqueItems": True,
            "items": {"type": "string", "pattern": f"^{CAMERA_NAME.pattern}$"},
        },
        "keyframes": {"type": "array", "items": _FRAME_INDEX},
        "rendered": {"type": "array", "items": _FRAME_INDEX},
        "frames": {
            "type": "object",
            "required": [
                "gripper_pose",
                "gripper_open",
                "gripper_joint_positions",
                "joint_positions",
                "joint_velocities",
                "ignore_collisions",
            ],
            "properties": {
                "gripper_pose": {"type": "array", "minItems": 1, "items": _vector(7)},
                "gripper_open": {"type": "array", "items": _NUMBER},
                "gripper_joint_positions": {"type": "array", "items": _vector(2)},
                "joint_positions": {"type": "array", "items": _vector()},
                "joint_velocities": {"type": "array", "items": _vector()},
                "ignore_collisions": {"type": "array", "items": _NUMBER},
            },
        },
        "camera_params": {
            "type": "object",
            "propertyNames": {"pattern": "^(0|[1-9][0-9]*)$"},
            "additionalProperties": {"type": "object", "additionalProperties": _CAMERA},
        },
        "settings": {"type": "object"},
    },
}
"""The schema of ``episode.json`` (Draft 2020-12)."""

_JSON_TYPES = {dict: "an object", list: "an array", str: "a string", bool: "a boolean", type(None): "null"}
_QUOTE_LIMIT = 60  # characters of a bad value an error quotes


def check_camera_name(name, where: str) -> str:
    """``name`` if it is a plain camera name (:data:`CAMERA_NAME`), else an
    :class:`EpisodeFormatError` naming ``where`` and the camera."""
    if not isinstance(name, str) or CAMERA_NAME.fullmatch(name) is None:
        raise EpisodeFormatError(f"{where}: camera name {_quote(name)}: expected {CAMERA_NAME_RULE}")
    return name


def key_path(parts) -> str:
    """``("frames", "gripper_pose", 3)`` -> ``frames.gripper_pose[3]`` (``<root>`` for none)."""
    text = ""
    for part in parts:
        if not isinstance(part, int) and not re.fullmatch(r"[\w-]{1,40}", str(part)):
            part = _quote(str(part))  # a key of the file's own making: quoted, and short
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text or "<root>"


def _quote(value) -> str:
    text = repr(value)
    return text if len(text) <= _QUOTE_LIMIT else text[: _QUOTE_LIMIT - 3] + "..."


def _json_type(value) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a number"
    return _JSON_TYPES.get(type(value), type(value).__name__)


@cache
def _validator():
    from jsonschema import Draft202012Validator

    Draft202012Validator.check_schema(EPISODE_SCHEMA)
    return Draft202012Validator(EPISODE_SCHEMA)


def _expected(error) -> str:
    """What the failed schema keyword asked for, in words, quoting at most a short bit of the value."""
    kind, want, got = error.validator, error.validator_value, error.instance
    if kind == "type":
        types = " or ".join(want) if isinstance(want, list) else want
        return f"expected {types}, got {_json_type(got)}"
    if kind == "required":
        missing = next((k for k in want if isinstance(got, dict) and k not in got), want)
        return f"missing key {missing!r}"
    if kind in ("minItems", "maxItems"):
        exact = error.schema.get("minItems") == error.schema.get("maxItems")
        bound = "" if exact else ("at least " if kind == "minItems" else "at most ")
        return f"expected {bound}{want} item(s), got {len(got)}"
    if kind == "minLength":
        return f"expected at least {want} character(s), got {_quote(got)}"
    if kind in ("minimum", "exclusiveMinimum"):
        return f"expected {'>' if kind == 'exclusiveMinimum' else '>='} {want}, got {_quote(got)}"
    if kind == "pattern" and error.relative_path and error.relative_path[0] == "cameras":
        return f"camera name {_quote(got)}: expected {CAMERA_NAME_RULE}"
    if kind == "propertyNames":
        return f"frame key {_quote(got)}: expected a frame index (digits)"
    if kind == "const":
        return f"expected {want!r}, got {_quote(got)}"
    if kind == "uniqueItems":
        return "expected distinct names"
    return error.message[:200]


def _is_number(value) -> bool:
    return type(value) is float or type(value) is int  # JSON numbers; bool is not one


def _numbers(values) -> bool:
    """``values`` is a list of numbers."""
    return type(values) is list and all(map(_is_number, values))


def _numeric_rows(rows) -> bool:
    """``rows`` is a non-empty list of equally long lists of numbers."""
    if type(rows) is not list or not rows or type(rows[0]) is not list:
        return False
    width = len(rows[0])
    return all(type(row) is list and len(row) == width and _numbers(row) for row in rows)


def _schema_view(meta: dict) -> dict:
    """What the schema is checked on: ``meta``, with the bulk cut down to what decides the
    answer (the schema checks one frame of 1000 in microseconds instead of 1000 in a second).

    A per-frame list of numbers, or of equally long lists of numbers, is valid exactly when its
    first entry is (its item schema constrains only type and length), so only that is kept; every
    per-frame length is checked by :func:`validate_episode_meta` on the whole file. A camera entry
    whose matrices are numeric is checked with zeros of their shape (the schema constrains no matrix
    value), once per distinct entry, at its first place (where an error about it is reported)."""
    view = dict(meta)
    frames = meta.get("frames")
    if isinstance(frames, dict):
        view["frames"] = {k: v[:1] if _numbers(v) or _numeric_rows(v) else v for k, v in frames.items()}
    params = meta.get("camera_params")
    if isinstance(params, dict):
        seen: set[str] = set()
        view["camera_params"] = {}
        for t, by_camera in params.items():
            if not isinstance(by_camera, dict):
                view["camera_params"][t] = by_camera
                continue
            kept = {}
            for name, entry in by_camera.items():
                if isinstance(entry, dict):
                    entry = dict(entry)
                    for key in ("intrinsics", "extrinsics"):
                        if _numeric_rows(entry.get(key)):
                            entry[key] = [[0] * len(entry[key][0]) for _ in entry[key]]
                key = repr(entry)
                if key not in seen:
                    seen.add(key)
                    kept[name] = entry
            view["camera_params"][t] = kept
    return view


def _non_finite(meta) -> tuple | None:
    """The key path of the first NaN or infinite number in ``meta``, walked without recursion."""
    stack = [((), meta)]
    while stack:
        path, value = stack.pop()
        if type(value) is float and not math.isfinite(value):
            return path
        if isinstance(value, dict):
            stack.extend(reversed([((*path, k), v) for k, v in value.items()]))
        elif isinstance(value, list) and not (_numbers(value) and all(map(math.isfinite, value))):
            stack.extend(reversed([((*path, i), v) for i, v in enumerate(value)]))
    return None


def validate_episode_meta(meta, where) -> None:
    """Check a parsed ``episode.json`` (``where``: the file, for the message) against
    :data:`EPISODE_SCHEMA` and the rules the schema cannot state; raise :class:`EpisodeFormatError`
    naming the first key path that breaks one."""
    from jsonschema.exceptions import best_match

    error = best_match(_validator().iter_errors(_schema_view(meta) if isinstance(meta, dict) else meta))
    if error is not None:
        path = list(error.absolute_path)
        if error.validator == "propertyNames":
            path = path or ["camera_params"]
        raise EpisodeFormatError(f"{where}: {key_path(path)}: {_expected(error)}")
    bad = _non_finite(meta)
    if bad is not None:
        raise EpisodeFormatError(f"{where}: {key_path(bad)}: expected a finite number, got NaN or infinity")
    frames = meta["frames"]
    n = len(frames["gripper_pose"])
    for key, values in frames.items():
        if isinstance(values, list) and len(values) != n:
            raise EpisodeFormatError(
                f"{where}: frames.{key}: expected {n} entries (one per frame, as frames.gripper_pose), "
                f"got {len(values)}"
            )
    for key in ("joint_positions", "joint_velocities"):
        widths = {len(v) for v in frames[key]}
        if len(widths) > 1:
            raise EpisodeFormatError(
                f"{where}: frames.{key}: expected the same number of joints at every frame, got {sorted(widths)}"
            )
    for t, pose in enumerate(frames["gripper_pose"]):
        norm = math.hypot(*pose[3:])
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise EpisodeFormatError(
                f"{where}: frames.gripper_pose[{t}]: expected a unit quaternion (qx qy qz qw), got norm {norm:.4g}"
            )
    for key in ("keyframes", "rendered"):
        for i, t in enumerate(meta[key]):
            if t >= n:
                raise EpisodeFormatError(f"{where}: {key}[{i}]: frame {t} out of range (the episode has {n} frames)")
    cameras = [check_camera_name(c, f"{where}: cameras") for c in meta["cameras"]]
    params = meta["camera_params"]
    rendered = sorted(set(meta["rendered"]))
    if sorted(int(t) for t in params) != rendered:
        raise EpisodeFormatError(
            f"{where}: camera_params: expected one entry per rendered frame {rendered}, got frames "
            f"{sorted(int(t) for t in params)}"
        )
    for t, by_camera in params.items():
        missing = [c for c in cameras if c not in by_camera]
        if missing:
            raise EpisodeFormatError(f"{where}: camera_params.{t}: missing camera {missing[0]!r} (cameras: {cameras})")
        extra = [c for c in by_camera if c not in cameras]
        if extra:
            raise EpisodeFormatError(f"{where}: camera_params.{t}: camera {_quote(extra[0])} is not in cameras")
        for name, camera in by_camera.items():
            if camera["far"] <= camera["near"]:
                raise EpisodeFormatError(f"{where}: camera_params.{t}.{name}.far: expected > near ({camera['near']})")
