"""The ``vihe/1`` policy-server protocol: requests checked field by field into an
:class:`~vihe.data.observation.Observation`, replies and errors built as plain maps.

Every check names the field (:attr:`ProtocolError.field`, the error reply's ``field``), what it
got (quoted short: a reply never amplifies its request) and what it expected (the specification,
limits included: ``docs/serving.md``). Numbers are checked in the dtype the policy computes in
(float32), so a value finite in float64 but not in float32 is refused. Camera requests are fused
here into one world-frame cloud, the trained cameras first in the policy's order, so a request
carrying the cameras a policy was trained with answers exactly what the local policy answers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vihe.data.observation import Observation
from vihe.data.pointcloud import median_depth, points_inside_bounds
from vihe.errors import VIHEError
from vihe.geometry.cameras import PinholeCamera
from vihe.serving.codec import quote

PROTOCOL = "vihe/1"
REQUEST_FIELDS = {
    "type",
    "id",
    "instruction",
    "step",
    "gripper_pose",
    "gripper_open",
    "finger_positions",
    "cameras",
    "points",
    "colors",
}
REQUIRED_FIELDS = ("instruction", "step", "gripper_pose", "gripper_open")
CAMERA_FIELDS = {"rgb", "depth", "intrinsics", "extrinsics"}
MAX_STEP = 2**31
"""``step`` lies in ``0 <= step < MAX_STEP``."""
ROTATION_TOLERANCE = 1e-4
"""An extrinsics rotation ``R`` must have ``|R R^T - I| <= 1e-4`` (each entry) and ``det R > 0`` (no reflection)."""
UNIT_TOLERANCE = 1e-3
"""A quaternion's norm must lie within ``1 +- 1e-3`` (requests and answers)."""


@dataclass(frozen=True)
class Limits:
    """What one request may carry."""

    max_cameras: int = 8
    max_image_side: int = 2048
    max_points: int = 2_000_000
    max_instruction_chars: int = 1000  # the encoders read 77 tokens at most: far fewer characters
    max_id_chars: int = 256  # a string or bytes ``id``
    max_camera_name_chars: int = 64


class ProtocolError(VIHEError, ValueError):
    """A request the server cannot answer; the message names the field and what was expected,
    ``field`` the field itself (``cameras.front.intrinsics``; ``request`` for the map as a whole,
    ``action`` for an answer the server refuses to send)."""

    def __init__(self, message: str, field: str) -> None:
        super().__init__(message, param=field)

    @property
    def field(self) -> str:
        return self.param


@dataclass
class Request:
    """A checked inference request."""

    id: object
    instruction: str
    step: int
    observation: Observation


def _array(value, field: str, dtypes: tuple[str, ...], shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as an array of one of ``dtypes`` (numpy kinds+sizes, e.g. 'f4', 'u1') and ``shape``."""
    if isinstance(value, (list, tuple)) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        value = np.asarray(value, dtype=np.float64)  # a plain list of numbers is accepted for small vectors
    if not isinstance(value, np.ndarray):
        raise ProtocolError(f"{field}: expected an array, got {type(value).__name__}", field)
    code = f"{value.dtype.kind}{value.dtype.itemsize}"
    if code not in dtypes:
        raise ProtocolError(f"{field}: expected dtype {' or '.join(dtypes)}, got {value.dtype.str}", field)
    if len(value.shape) != len(shape) or any(e is not None and s != e for s, e in zip(value.shape, shape)):
        want = "(" + ", ".join("N" if e is None else str(e) for e in shape) + ")"
        raise ProtocolError(f"{field}: expected shape {want}, got {tuple(value.shape)}", field)
    return value


def _finite_in_float32(values: np.ndarray) -> bool:
    """Whether every value is finite as the float32 the policy computes with (1e39 is not)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return bool(np.isfinite(np.asarray(values).astype(np.float32)).all())


FLOATS = ("f4", "f8")


def _camera(name: str, spec, limits: Limits, depth_median: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """One camera's world-frame points and colours (uint8); ``depth_median`` > 1: its depth median-filtered
    first (:func:`vihe.data.pointcloud.median_depth`), as the policy's own fusion does."""
    where = f"cameras.{name}"
    if not isinstance(spec, dict):
        raise ProtocolError(f"{where}: expected a map with {', '.join(sorted(CAMERA_FIELDS))}", where)
    missing, extra = CAMERA_FIELDS - set(spec), set(spec) - CAMERA_FIELDS
    if missing or extra:
        raise ProtocolError(
            f"{where}: "
            + "; ".join(
                ([f"missing {', '.join(sorted(missing))}"] if missing else [])
                + ([f"unknown {_names(extra)}"] if extra else [])
            ),
            where,
        )
    rgb = _array(spec["rgb"], f"{where}.rgb", ("u1",), (None, None, 3))
    h, w = rgb.shape[:2]
    if max(h, w) > limits.max_image_side or h == 0 or w == 0:
        raise ProtocolError(f"{where}.rgb: {h}x{w} pixels; at most {limits.max_image_side} per side", f"{where}.rgb")
    depth = _array(spec["depth"], f"{where}.depth", ("f4",), (h, w))
    K = _array(spec["intrinsics"], f"{where}.intrinsics", FLOATS, (3, 3)).astype(np.float64)
    T = _array(spec["extrinsics"], f"{where}.extrinsics", FLOATS, (4, 4)).astype(np.float64)
    _check_intrinsics(K, f"{where}.intrinsics")
    _check_extrinsics(T, f"{where}.extrinsics")
    depth = np.where((depth > 0) & np.isfinite(depth), depth, np.nan)  # 0, NaN or inf: no reading
    if depth_median > 1:
        depth = median_depth(depth, depth_median)
    camera = PinholeCamera(K, T, 0.0, float("inf"), h, w)
    with np.errstate(over="ignore", invalid="ignore"):  # far points overflow to inf: cropped away
        return camera.depth_to_world(depth).reshape(-1, 3), rgb.reshape(-1, 3)


def _check_intrinsics(K: np.ndarray, field: str) -> None:
    """An OpenCV K ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``, finite, with positive focal lengths
    (so invertible: ``det K = fx fy``)."""
    form = np.isfinite(K).all() and K[1, 0] == 0 and K[2, 0] == 0 and K[2, 1] == 0 and K[2, 2] == 1
    if not form or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ProtocolError(
            f"{field}: expected an OpenCV K [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with finite, positive focal lengths",
            field,
        )
    with np.errstate(over="ignore", under="ignore", invalid="ignore", divide="ignore"):
        inverse_finite = np.isfinite(np.linalg.inv(K)).all()
    if not inverse_finite:  # focal lengths so small their inverse overflows
        raise ProtocolError(f"{field}: the matrix cannot be inverted in float64 (focal lengths too small)", field)


def _check_extrinsics(T: np.ndarray, field: str) -> None:
    """A finite camera-to-world transform: last row ``0 0 0 1``, a proper rotation (orthonormal,
    ``det = +1``: a reflection mirrors the scene)."""
    if not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ProtocolError(f"{field}: expected a finite camera-to-world transform with last row 0 0 0 1", field)
    R = T[:3, :3]
    with np.errstate(over="ignore", invalid="ignore"):  # a 1e300 entry overflows R R^T: not orthonormal
        orthonormal = np.allclose(R @ R.T, np.eye(3), atol=ROTATION_TOLERANCE, rtol=0)
    if not orthonormal:
        raise ProtocolError(f"{field}: the rotation part is not orthonormal (tolerance {ROTATION_TOLERANCE:g})", field)
    if np.linalg.det(R) < 0:
        raise ProtocolError(
            f"{field}: the rotation part is a reflection (det -1); a proper rotation is required", field
        )


def _quaternion_pose(value, field: str) -> np.ndarray:
    pose = _array(value, field, FLOATS, (7,)).astype(np.float64)
    if not _finite_in_float32(pose):
        raise ProtocolError(
            f"{field}: expected finite values (in float32, as the policy computes), got {quote(pose.tolist())}", field
        )
    norm = float(np.linalg.norm(pose[3:]))
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        raise ProtocolError(f"{field}: the quaternion (x, y, z, w) must be unit length, its norm is {norm:.6f}", field)
    return pose


def _names(keys, most: int = 5) -> str:
    """Some of ``keys``, each quoted short (a request may carry thousands of long ones)."""
    names = sorted((k if len(k) <= 40 else k[:37] + "...") if isinstance(k, str) else quote(k, 40) for k in keys)
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


def reply_id(message) -> object:
    """The ``id`` an error reply to ``message`` may echo: a valid scalar id, else None."""
    if not isinstance(message, dict):
        return None
    try:
        return _request_id(message.get("id"), Limits())
    except ProtocolError:
        return None


def _request_id(value, limits: Limits):
    """``id``: None, a bool, a number or a short string or bytes (echoed as sent)."""
    if isinstance(value, np.generic) and value.dtype.kind in "biuf":
        value = value.item()
    if value is None or isinstance(value, (bool, int, float)):
        return value
    if isinstance(value, (str, bytes)):
        if len(value) > limits.max_id_chars:
            raise ProtocolError(f"id: {len(value)} characters; at most {limits.max_id_chars}", "id")
        return value
    raise ProtocolError(f"id: expected a scalar (null, bool, number or string), got {type(value).__name__}", "id")


def parse_request(
    message, workspace, trained_cameras=(), limits: Limits | None = None, depth_median: int = 0
) -> Request:
    """A checked :class:`Request` from a decoded message; raises :class:`ProtocolError`.
    ``depth_median``: the policy's ``data.depth_median``, applied to camera requests' depth (a
    point request's cloud is the client's own, taken as it comes)."""
    limits = limits or Limits()
    if not isinstance(message, dict):
        raise ProtocolError(f"expected a map (a msgpack object), got {type(message).__name__}", "request")
    kind = message.get("type", "infer")
    if not (isinstance(kind, str) and kind == "infer"):  # an array's != is elementwise
        raise ProtocolError(f"type: unknown message type {quote(kind)} (a client sends 'infer')", "type")
    extra = set(message) - REQUEST_FIELDS
    if extra:
        raise ProtocolError(
            f"unknown field(s) {_names(extra)}; a request has {', '.join(sorted(REQUEST_FIELDS))}", "request"
        )
    missing = [f for f in REQUIRED_FIELDS if f not in message]
    if missing:
        raise ProtocolError(f"missing field(s) {', '.join(missing)}", missing[0])
    request_id = _request_id(message.get("id"), limits)
    instruction, step, gripper_open = message["instruction"], message["step"], message["gripper_open"]
    if not isinstance(instruction, str) or not instruction.strip():
        raise ProtocolError(f"instruction: expected a non-empty string, got {quote(instruction)}", "instruction")
    if len(instruction) > limits.max_instruction_chars:
        raise ProtocolError(
            f"instruction: {len(instruction)} characters; at most {limits.max_instruction_chars}", "instruction"
        )
    if isinstance(step, np.integer):
        step = int(step)
    if isinstance(step, bool) or not isinstance(step, int) or not 0 <= step < MAX_STEP:
        raise ProtocolError(
            f"step: expected an integer >= 0 and < 2**31 (decisions so far in this episode), got {quote(step)}", "step"
        )
    if isinstance(gripper_open, np.bool_):
        gripper_open = bool(gripper_open)
    if not isinstance(gripper_open, bool):
        raise ProtocolError(f"gripper_open: expected true or false, got {quote(gripper_open)}", "gripper_open")
    pose = _quaternion_pose(message["gripper_pose"], "gripper_pose")
    fingers = np.zeros(2)
    if message.get("finger_positions") is not None:
        fingers = _array(message["finger_positions"], "finger_positions", FLOATS, (2,)).astype(np.float64)
        if not _finite_in_float32(fingers):
            raise ProtocolError(
                f"finger_positions: expected finite values (in float32, as the policy computes), "
                f"got {quote(fingers.tolist())}",
                "finger_positions",
            )
    points, colors, form = _cloud(message, trained_cameras, limits, depth_median)
    keep = points_inside_bounds(points, workspace)
    if not keep.any():
        raise ProtocolError(
            f"the cloud has no point inside the workspace {list(map(float, workspace))} "
            f"({len(points)} points before cropping): check extrinsics, depth units (metres) and the workspace",
            form,
        )
    observation = Observation(
        cameras={},
        gripper_pose=pose,
        gripper_open=float(gripper_open),
        gripper_joint_positions=fingers,
        points=points[keep].astype(np.float32),
        colors=colors[keep],
    )
    return Request(request_id, instruction, step, observation)


def _cloud(message: dict, trained_cameras, limits: Limits, depth_median: int = 0) -> tuple[np.ndarray, np.ndarray, str]:
    """The request's points ``(N, 3)``, colours ``(N, 3)`` uint8 and which form carried them."""
    has_cameras, has_points = message.get("cameras") is not None, message.get("points") is not None
    if has_cameras == has_points:
        given = "both" if has_cameras else "neither"
        raise ProtocolError(f"expected either cameras or points (with colors), not {given}", "cameras")
    if has_points:
        points = _array(message["points"], "points", ("f4",), (None, 3))
        if len(points) > limits.max_points:
            raise ProtocolError(f"points: {len(points)} points; at most {limits.max_points}", "points")
        if message.get("colors") is None:
            raise ProtocolError("colors: required with points (uint8 (N, 3))", "colors")
        colors = _array(message["colors"], "colors", ("u1",), (len(points), 3))
        return points, colors, "points"
    if message.get("colors") is not None:
        raise ProtocolError("colors: only with points (cameras carry their rgb)", "colors")
    cameras = message["cameras"]
    if not isinstance(cameras, dict) or not cameras:
        raise ProtocolError("cameras: expected a map of camera name -> {rgb, depth, intrinsics, extrinsics}", "cameras")
    if len(cameras) > limits.max_cameras:
        raise ProtocolError(f"cameras: {len(cameras)} cameras; at most {limits.max_cameras}", "cameras")
    for name in cameras:
        if not isinstance(name, str) or not 0 < len(name) <= limits.max_camera_name_chars:
            raise ProtocolError(
                f"cameras: a camera name is a string of 1 to {limits.max_camera_name_chars} characters, "
                f"got {quote(name, 80)}",
                "cameras",
            )
    names = [n for n in trained_cameras if n in cameras] + [n for n in cameras if n not in trained_cameras]
    parts = [_camera(n, cameras[n], limits, depth_median) for n in names]
    return np.concatenate([p for p, _ in parts]), np.concatenate([c for _, c in parts]), "cameras"


def metadata(policy_name: str, config) -> dict:
    """The first message of every connection."""
    return {
        "type": "metadata",
        "protocol": PROTOCOL,
        "policy": policy_name,
        "workspace": [float(x) for x in config.workspace],
        "cameras": list(config.data.cameras),
        "stages": int(config.inference_stages),
    }


MAX_ERROR_CHARS = 1000
"""The longest ``error`` text of a reply (its quotes are shorter still: :data:`~vihe.serving.codec.QUOTE_CHARS`)."""


def error_reply(message: str, request_id=None, field: str = "request") -> dict:
    """``{"type": "error", "id", "error", "field"}``; the text cut to :data:`MAX_ERROR_CHARS`."""
    if len(message) > MAX_ERROR_CHARS:
        message = message[: MAX_ERROR_CHARS - 3] + "..."
    return {"type": "error", "id": request_id, "error": message, "field": field}
