"""Fuzzing the policy server: valid ``vihe/1`` requests, Hypothesis strategies that mutate them
(values, types, shapes, dtypes, keys) or send raw bytes, and the property every reply must hold.

Shared by ``tests/serving/test_fuzz.py`` (a few hundred examples in CI) and
``python -m benchmarks.fuzz_server --examples 100000`` (long runs). Needs ``hypothesis`` (the
``dev`` extra); nothing else in vihe imports this module.
"""

from __future__ import annotations

import re

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from vihe.serving.codec import packb
from vihe.serving.protocol import CAMERA_FIELDS, REQUEST_FIELDS, UNIT_TOLERANCE
from vihe.testing import TINY_POLICY

MAX_ERROR_REPLY_BYTES = 4096
"""An error reply's encoded size stays below this, whatever the request carried."""


def tiny_policy(seed: int = 0):
    """A randomly initialised small VIHE policy (``cpu-small`` with :data:`TINY_POLICY`), on the CPU."""
    import torch

    from vihe.policies.vihe.policy import VIHEPolicy
    from vihe.training.config import load_train_config

    config = load_train_config("cpu-small", TINY_POLICY).policy
    torch.manual_seed(seed)
    return VIHEPolicy(config).eval()


def valid_request(workspace, form: str = "points", seed: int = 0) -> dict:
    """A request the server answers: 64 points inside ``workspace`` (``form="points"``), or one
    8x8 RGB-D camera above it looking down (``form="cameras"``)."""
    rng = np.random.default_rng(seed)
    low, high = np.asarray(workspace[:3], np.float64), np.asarray(workspace[3:], np.float64)
    centre = (low + high) / 2
    request = {
        "type": "infer",
        "id": int(seed),
        "instruction": "open the top drawer",
        "step": 0,
        "gripper_pose": np.array([*centre, 0.0, 0.0, 0.0, 1.0]),
        "gripper_open": True,
        "finger_positions": np.array([0.04, 0.04]),
    }
    if form == "points":
        request["points"] = (low + rng.random((64, 3)) * (high - low)).astype(np.float32)
        request["colors"] = rng.integers(0, 256, (64, 3), dtype=np.uint8)
        return request
    height = 0.5  # metres above the workspace's top
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # x right, y down, z forward: looking down (-z)
    T[:3, 3] = [centre[0], centre[1], high[2] + height]
    depth = np.full((8, 8), high[2] + height - centre[2], np.float32)
    request["cameras"] = {
        "front": {
            "rgb": rng.integers(0, 256, (8, 8, 3), dtype=np.uint8),
            "depth": depth,
            "intrinsics": np.array([[16.0, 0.0, 4.0], [0.0, 16.0, 4.0], [0.0, 0.0, 1.0]]),
            "extrinsics": T,
        }
    }
    return request


# ---------------------------------------------------------------------------------- values
SPECIAL_FLOATS = [
    float("nan"),
    float("inf"),
    -float("inf"),
    1e39,
    -1e39,
    3.5e38,
    -3.5e38,
    3.4e38,
    1e-45,
    0.0,
    -1.0,
    1e300,
]
"""NaN, infinities, values finite in float64 but infinite in float32 (1e39, 3.5e38), the float32 edge, ..."""
SPECIAL_INTS = [-1, 0, 2**31 - 1, 2**31, 2**63 - 1, 2**63, 2**64 - 1, -(2**63)]
DTYPES = ["<f4", "<f8", "<f2", "|u1", "<i8", "<u2", "|b1", "<i4"]

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.sampled_from(SPECIAL_INTS),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(SPECIAL_FLOATS),
    st.text(max_size=40),
    st.binary(max_size=40),
)
small_arrays = st.sampled_from(DTYPES).flatmap(
    lambda dtype: hnp.arrays(np.dtype(dtype), hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5))
)
values = st.recursive(
    st.one_of(scalars, small_arrays),
    lambda inner: st.one_of(st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=12), inner, max_size=5)),
    max_leaves=12,
)
"""Any value a decoded message may hold: scalars (special ones too), small arrays of many dtypes,
nested maps and lists."""


def _transforms(value):
    """Strategies of a value near ``value``: another dtype or shape, scaled, one element replaced."""
    options = [values]
    if isinstance(value, np.ndarray) and value.size:
        array = value
        options += [
            st.sampled_from(DTYPES).map(lambda d: _astype(array, d)),
            st.sampled_from(SPECIAL_FLOATS).map(lambda f: _scaled(array, f)),
            st.tuples(st.integers(0, array.size - 1), st.sampled_from(SPECIAL_FLOATS)).map(
                lambda change: _with_element(array, *change)
            ),
            st.just(array.reshape(-1)),
            st.just(array.reshape(-1)[:-1]),
            st.just(array[None]),
            st.just(array.tolist()),
        ]
    if isinstance(value, str):
        options += [st.just(value * 2000), st.just(" "), st.just(""), st.just(value.encode())]
    if isinstance(value, int) and not isinstance(value, bool) and -(2**63) <= value < 2**63:
        options += [st.sampled_from(SPECIAL_INTS), st.just(float(value)), st.just(np.int64(value))]
    return st.one_of(*options)


def _astype(array: np.ndarray, dtype: str) -> np.ndarray:
    with np.errstate(all="ignore"):
        return array.astype(dtype)


def _scaled(array: np.ndarray, factor: float) -> np.ndarray:
    with np.errstate(all="ignore"):
        return (array.astype(np.float64) * factor).astype(array.dtype) if array.dtype.kind == "f" else array * 0


def _with_element(array: np.ndarray, index: int, number: float) -> np.ndarray:
    out = array.copy()
    with np.errstate(all="ignore"):
        out.reshape(-1)[index] = number if out.dtype.kind == "f" else 0
    return out


NUMERIC_FIELDS = ("gripper_pose", "finger_positions", "points")
CAMERA_CHANGES = {
    "singular intrinsics": lambda c: {**c, "intrinsics": np.zeros((3, 3))},
    "negative focal lengths": lambda c: {**c, "intrinsics": -c["intrinsics"]},
    "tiny focal lengths": lambda c: {**c, "intrinsics": np.diag([1e-300, 1e-300, 1.0])},
    "reflection": lambda c: {**c, "extrinsics": c["extrinsics"] @ np.diag([-1.0, 1.0, 1.0, 1.0])},
    "scaled rotation": lambda c: {**c, "extrinsics": c["extrinsics"] @ np.diag([2.0, 2.0, 2.0, 1.0])},
    "far away": lambda c: {**c, "extrinsics": c["extrinsics"] + np.pad(np.full((3, 1), 1e300), ((0, 1), (3, 0)))},
    "huge depth": lambda c: {**c, "depth": np.full_like(c["depth"], 3e38)},
}


@st.composite
def mutated_requests(draw, workspace) -> dict:
    """A valid request (points or cameras form) with 0 to 3 of its fields changed, dropped or added."""
    form = draw(st.sampled_from(["points", "cameras"]))
    request = valid_request(workspace, form, seed=draw(st.integers(0, 3)))
    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.sampled_from(["change", "change", "number", "number", "drop", "add", "camera", "camera name"]))
        if kind == "number":  # one value of a numeric field made special: NaN, inf, 1e39 (inf in float32), ...
            numeric = sorted(k for k in NUMERIC_FIELDS if isinstance(request.get(k), np.ndarray) and request[k].size)
            if numeric:
                key = draw(st.sampled_from(numeric))
                index = draw(st.integers(0, request[key].size - 1))
                request[key] = _with_element(request[key], index, draw(st.sampled_from(SPECIAL_FLOATS)))
        elif kind == "change":
            key = draw(st.sampled_from(sorted(REQUEST_FIELDS)))
            request[key] = draw(_transforms(request.get(key)))
        elif kind == "drop" and request:
            request.pop(draw(st.sampled_from(sorted(request, key=str))))
        elif kind == "add":
            request[draw(st.one_of(st.text(max_size=20), st.integers(-(2**63), 2**63 - 1)))] = draw(values)
        elif kind == "camera" and isinstance(request.get("cameras"), dict) and "front" in request["cameras"]:
            camera = request["cameras"]["front"]
            if draw(st.booleans()):
                change = CAMERA_CHANGES[draw(st.sampled_from(sorted(CAMERA_CHANGES)))]
                request["cameras"] = {"front": change(camera)}
            else:
                field = draw(st.sampled_from(sorted(CAMERA_FIELDS)))
                request["cameras"] = {"front": {**camera, field: draw(_transforms(camera[field]))}}
        elif kind == "camera name" and isinstance(request.get("cameras"), dict) and request["cameras"]:
            name = draw(st.one_of(st.text(max_size=100), st.integers(-(2**63), 2**63 - 1), st.just("x" * 5000)))
            request["cameras"] = {name: next(iter(request["cameras"].values()))}
    return request


@st.composite
def numeric_mutations(draw, workspace) -> dict:
    """A valid request with one or two numbers made special (:data:`SPECIAL_FLOATS`), in the
    gripper pose, the fingers, the points or a camera's depth, intrinsics or extrinsics: the
    inputs that once gave NaN actions."""
    form = draw(st.sampled_from(["points", "cameras"]))
    request = valid_request(workspace, form, seed=draw(st.integers(0, 3)))
    for _ in range(draw(st.integers(1, 2))):
        if form == "cameras" and draw(st.booleans()):
            camera = request["cameras"]["front"]
            key = draw(st.sampled_from(["depth", "intrinsics", "extrinsics"]))
            index = draw(st.integers(0, camera[key].size - 1))
            camera[key] = _with_element(camera[key], index, draw(st.sampled_from(SPECIAL_FLOATS)))
            continue
        key = draw(st.sampled_from([k for k in NUMERIC_FIELDS if k in request]))
        index = draw(st.integers(0, request[key].size - 1))
        request[key] = _with_element(request[key], index, draw(st.sampled_from(SPECIAL_FLOATS)))
    return request


def _corrupted(frame: bytes, edits: list[tuple[int, int]]) -> bytes:
    data = bytearray(frame)
    for position, byte in edits:
        if data:
            data[position % len(data)] = byte
    return bytes(data)


def frames(workspace):
    """Frames a server may receive: encoded mutated requests (mostly), raw bytes, valid frames
    with bytes overwritten or cut, and deeply nested maps."""
    encoded = mutated_requests(workspace).map(packb)
    corrupted = st.builds(
        _corrupted,
        st.sampled_from(["points", "cameras"]).map(lambda f: packb(valid_request(workspace, f))),
        st.lists(st.tuples(st.integers(0, 2**20), st.integers(0, 255)), min_size=1, max_size=4),
    )
    truncated = st.builds(lambda frame, n: frame[:n], st.just(packb(valid_request(workspace))), st.integers(0, 2000))
    nested = st.integers(1, 5000).map(lambda depth: b"\x81\xabinstruction" + b"\x91" * depth + b"\xc0")
    return st.one_of(encoded, encoded, encoded, st.binary(max_size=200), corrupted, truncated, nested)


# ---------------------------------------------------------------------------------- the property
def outcome_key(reply: dict) -> str:
    """``action``, or the field an error names (camera names replaced by ``*``)."""
    if reply["type"] == "action":
        return "action"
    return re.sub(r"^cameras\.[^.]+", "cameras.*", reply["field"])


def check_reply(reply, workspace) -> str:
    """Assert the guarantees of a reply (an ``AssertionError`` says which broke); its :func:`outcome_key`.

    * an error names a field (``frame``, ``request``, ``action``, a request field or
      ``cameras.<name>[.<field>]``) and encodes to fewer than :data:`MAX_ERROR_REPLY_BYTES`;
    * an action is finite, its quaternion of unit length, its position inside ``workspace``.
    """
    assert isinstance(reply, dict) and reply.get("type") in ("action", "error"), reply
    size = len(packb(reply))
    if reply["type"] == "error":
        field = reply.get("field")
        top = field.split(".")[0] if isinstance(field, str) else None
        assert top in REQUEST_FIELDS | {"frame", "request", "action"}, f"error names no field: {reply!r:.300}"
        assert size < MAX_ERROR_REPLY_BYTES, f"error reply of {size} bytes: {reply['error'][:300]!r}"
        return outcome_key(reply)
    position, quaternion = np.asarray(reply["position"]), np.asarray(reply["quaternion"])
    assert position.shape == (3,) and quaternion.shape == (4,), reply
    assert np.isfinite(position).all() and np.isfinite(quaternion).all(), reply
    assert np.isfinite(np.asarray(reply["stage_poses"])).all(), reply
    assert abs(float(np.linalg.norm(quaternion)) - 1.0) <= UNIT_TOLERANCE, reply
    low, high = np.asarray(workspace[:3]), np.asarray(workspace[3:])
    assert ((position >= low - 1e-9) & (position <= high + 1e-9)).all(), f"outside the workspace: {position}"
    return "action"
