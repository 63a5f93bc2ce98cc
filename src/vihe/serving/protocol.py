"""The ``vihe/1`` policy-server protocol: requests checked field by field into an
:class:`~vihe.data.observation.Observation`, replies and errors built as plain maps.

Every check names the field, what it got and what it expected (the specification:
``docs/serving.md``). Camera requests are fused here into one world-frame cloud, the trained cameras first in
the policy's order, so a request carrying the cameras a policy was trained with answers exactly
what the local policy answers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vihe.data.observation import Observation
from vihe.data.pointcloud import points_inside_bounds
from vihe.geometry.cameras import PinholeCamera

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


@dataclass(frozen=True)
class Limits:
    """What one request may carry."""

    max_cameras: int = 8
    max_image_side: int = 2048
    max_points: int = 2_000_000


class ProtocolError(ValueError):
    """A request the server cannot answer; the message names the field and what was expected."""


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
        raise ProtocolError(f"{field}: expected an array, got {type(value).__name__}")
    code = f"{value.dtype.kind}{value.dtype.itemsize}"
    if code not in dtypes:
        raise ProtocolError(f"{field}: expected dtype {' or '.join(dtypes)}, got {value.dtype.str}")
    if len(value.shape) != len(shape) or any(e is not None and s != e for s, e in zip(value.shape, shape)):
        want = "(" + ", ".join("N" if e is None else str(e) for e in shape) + ")"
        raise ProtocolError(f"{field}: expected shape {want}, got {tuple(value.shape)}")
    return value


FLOATS = ("f4", "f8")


def _camera(name: str, spec, limits: Limits) -> tuple[np.ndarray, np.ndarray]:
    """One camera's world-frame points and colours (uint8)."""
    where = f"cameras.{name}"
    if not isinstance(spec, dict):
        raise ProtocolError(f"{where}: expected a map with {', '.join(sorted(CAMERA_FIELDS))}")
    missing, extra = CAMERA_FIELDS - set(spec), set(spec) - CAMERA_FIELDS
    if missing or extra:
        raise ProtocolError(
            f"{where}: "
            + "; ".join(
                ([f"missing {', '.join(sorted(missing))}"] if missing else [])
                + ([f"unknown {', '.join(sorted(map(str, extra)))}"] if extra else [])
            )
        )
    rgb = _array(spec["rgb"], f"{where}.rgb", ("u1",), (None, None, 3))
    h, w = rgb.shape[:2]
    if max(h, w) > limits.max_image_side or h == 0 or w == 0:
        raise ProtocolError(f"{where}.rgb: {h}x{w} pixels; at most {limits.max_image_side} per side")
    depth = _array(spec["depth"], f"{where}.depth", ("f4",), (h, w))
    K = _array(spec["intrinsics"], f"{where}.intrinsics", FLOATS, (3, 3)).astype(np.float64)
    T = _array(spec["extrinsics"], f"{where}.extrinsics", FLOATS, (4, 4)).astype(np.float64)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ProtocolError(f"{where}.intrinsics: expected an OpenCV K with finite, positive focal lengths")
    if not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ProtocolError(f"{where}.extrinsics: expected a finite camera-to-world transform with last row 0 0 0 1")
    if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4):
        raise ProtocolError(f"{where}.extrinsics: the rotation part is not orthonormal")
    depth = np.where((depth > 0) & np.isfinite(depth), depth, np.nan)  # 0, NaN or inf: no reading
    camera = PinholeCamera(K, T, 0.0, float("inf"), h, w)
    return camera.depth_to_world(depth).reshape(-1, 3), rgb.reshape(-1, 3)


def _quaternion_pose(value, field: str) -> np.ndarray:
    pose = _array(value, field, FLOATS, (7,)).astype(np.float64)
    if not np.isfinite(pose).all():
        raise ProtocolError(f"{field}: expected finite values, got {pose.tolist()}")
    norm = float(np.linalg.norm(pose[3:]))
    if abs(norm - 1.0) > 1e-3:
        raise ProtocolError(f"{field}: the quaternion (x, y, z, w) must be unit length, its norm is {norm:.6f}")
    return pose


def parse_request(message, workspace, trained_cameras=(), limits: Limits | None = None) -> Request:
    """A checked :class:`Request` from a decoded message; raises :class:`ProtocolError`."""
    limits = limits or Limits()
    if not isinstance(message, dict):
        raise ProtocolError(f"expected a map (a msgpack object), got {type(message).__name__}")
    kind = message.get("type", "infer")
    if kind != "infer":
        raise ProtocolError(f"type: unknown message type {kind!r} (a client sends 'infer')")
    extra = sorted(map(str, set(message) - REQUEST_FIELDS))
    if extra:
        raise ProtocolError(f"unknown field(s) {', '.join(extra)}; a request has {', '.join(sorted(REQUEST_FIELDS))}")
    missing = [f for f in REQUIRED_FIELDS if f not in message]
    if missing:
        raise ProtocolError(f"missing field(s) {', '.join(missing)}")
    instruction, step, gripper_open = message["instruction"], message["step"], message["gripper_open"]
    if not isinstance(instruction, str) or not instruction.strip():
        raise ProtocolError(f"instruction: expected a non-empty string, got {instruction!r}")
    if isinstance(step, np.integer):
        step = int(step)
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise ProtocolError(f"step: expected an integer >= 0 (decisions so far in this episode), got {step!r}")
    if isinstance(gripper_open, np.bool_):
        gripper_open = bool(gripper_open)
    if not isinstance(gripper_open, bool):
        raise ProtocolError(f"gripper_open: expected true or false, got {gripper_open!r}")
    pose = _quaternion_pose(message["gripper_pose"], "gripper_pose")
    fingers = np.zeros(2)
    if message.get("finger_positions") is not None:
        fingers = _array(message["finger_positions"], "finger_positions", FLOATS, (2,)).astype(np.float64)
        if not np.isfinite(fingers).all():
            raise ProtocolError("finger_positions: expected finite values")
    points, colors = _cloud(message, trained_cameras, limits)
    keep = points_inside_bounds(points, workspace)
    if not keep.any():
        raise ProtocolError(
            f"the cloud has no point inside the workspace {list(map(float, workspace))} "
            f"({len(points)} points before cropping): check extrinsics, depth units (metres) and the workspace"
        )
    observation = Observation(
        cameras={},
        gripper_pose=pose,
        gripper_open=float(gripper_open),
        gripper_joint_positions=fingers,
        points=points[keep].astype(np.float32),
        colors=colors[keep],
    )
    return Request(message.get("id"), instruction, step, observation)


def _cloud(message: dict, trained_cameras, limits: Limits) -> tuple[np.ndarray, np.ndarray]:
    has_cameras, has_points = message.get("cameras") is not None, message.get("points") is not None
    if has_cameras == has_points:
        given = "both" if has_cameras else "neither"
        raise ProtocolError(f"expected either cameras or points (with colors), not {given}")
    if has_points:
        points = _array(message["points"], "points", ("f4",), (None, 3))
        if len(points) > limits.max_points:
            raise ProtocolError(f"points: {len(points)} points; at most {limits.max_points}")
        if message.get("colors") is None:
            raise ProtocolError("colors: required with points (uint8 (N, 3))")
        colors = _array(message["colors"], "colors", ("u1",), (len(points), 3))
        return points, colors
    if message.get("colors") is not None:
        raise ProtocolError("colors: only with points (cameras carry their rgb)")
    cameras = message["cameras"]
    if not isinstance(cameras, dict) or not cameras:
        raise ProtocolError("cameras: expected a map of camera name -> {rgb, depth, intrinsics, extrinsics}")
    if len(cameras) > limits.max_cameras:
        raise ProtocolError(f"cameras: {len(cameras)} cameras; at most {limits.max_cameras}")
    names = [n for n in trained_cameras if n in cameras] + [n for n in cameras if n not in trained_cameras]
    parts = [_camera(str(n), cameras[n], limits) for n in names]
    return np.concatenate([p for p, _ in parts]), np.concatenate([c for _, c in parts])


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


def error_reply(message: str, request_id=None) -> dict:
    return {"type": "error", "id": request_id, "error": message}
