"""The Python client of a ``vihe serve`` policy: ``PolicyClient(url, token).infer(obs, instr, step)``.

It implements the policy interface (:class:`vihe.policies.base.Policy`), so ``make_policy
("ws://host:port")`` returns one and ``vihe sim eval --policy ws://...`` drives the simulator
through a server: the loop a real robot runs. Cameras are sent in OpenCV's convention (positive
focal lengths, x right, y down, z forward); RLBench's negative-focal-length cameras are converted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from vihe.data.observation import Observation
from vihe.errors import VIHEError
from vihe.geometry.cameras import PinholeCamera
from vihe.policies.base import Action
from vihe.serving.codec import packb, unpackb


class ServerError(VIHEError):
    """The server answered a request with an error, or could not be reached."""


def opencv_camera(camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """``(K, T_world_cam)`` in OpenCV's convention for ``camera``. A negative focal length (as
    RLBench stores) mirrors that camera axis: with ``D = diag(sign fx, sign fy, 1)``, ``K D`` and
    ``R D`` give every pixel and depth the same world point (``R D D^-1 K^-1 = R K^-1``)."""
    K = np.asarray(camera.intrinsics, dtype=np.float64)
    T = np.array(camera.extrinsics, dtype=np.float64)
    D = np.diag([np.sign(K[0, 0]) or 1.0, np.sign(K[1, 1]) or 1.0, 1.0])
    T[:3, :3] = T[:3, :3] @ D
    return K @ D, T


def observation_request(observation: Observation, instruction: str, step: int, request_id=None) -> dict:
    """The ``infer`` message for ``observation`` (its cameras, or its fused cloud)."""
    message = {
        "type": "infer",
        "id": request_id,
        "instruction": instruction,
        "step": int(step),
        "gripper_pose": np.asarray(observation.gripper_pose, dtype=np.float64),
        "gripper_open": bool(observation.gripper_open > 0.5),
        "finger_positions": np.asarray(observation.gripper_joint_positions, dtype=np.float64),
    }
    if observation.points is not None:
        message["points"] = np.asarray(observation.points, dtype=np.float32)
        message["colors"] = np.asarray(observation.colors, dtype=np.uint8)
        return message
    cameras = {}
    for name, view in observation.cameras.items():
        K, T = opencv_camera(view.camera)
        cameras[name] = {
            "rgb": np.ascontiguousarray(view.rgb, dtype=np.uint8),
            "depth": np.asarray(view.depth, dtype=np.float32),
            "intrinsics": K,
            "extrinsics": T,
        }
    message["cameras"] = cameras
    return message


@dataclass
class RemotePrediction:
    """A server's answer: the action and what came with it."""

    action: Action
    stage_poses: np.ndarray  # (S, 7) world poses, the last the action's (before safety limits)
    clamped: bool
    timing: dict


def _connect(url: str, **options):
    """A held connection (not a ``with`` block): websockets >= 17 asks for ``legacy=True`` to
    return one without a deprecation warning; older versions return one anyway."""
    import inspect

    from websockets.sync.client import connect

    if "legacy" in inspect.signature(connect).parameters:
        options["legacy"] = True
    return connect(url, **options)


class PolicyClient:
    """A connection to a policy server.

    Args:
        url: ``ws://host:port`` (or ``wss://``).
        token: the server's token, sent as ``Authorization: Bearer <token>``.
        timeout: seconds to wait for the connection and for each reply.
    """

    def __init__(self, url: str, token: str | None = None, timeout: float = 60.0) -> None:
        self.url, self.timeout, self.decisions, self._next_id = url, timeout, 0, 0
        self._headers = {"Authorization": f"Bearer {token}"} if token else None
        self._connect()
        self.name = f"server:{self.metadata.get('policy')}"

    def _connect(self) -> None:
        """Open the connection and read the metadata; waits up to ``timeout`` for a server that is
        still starting (connection refused)."""
        from websockets.exceptions import InvalidStatus

        deadline = time.monotonic() + self.timeout
        while True:
            try:
                options = {"additional_headers": self._headers, "max_size": None, "compression": None}
                self._ws = _connect(self.url, open_timeout=self.timeout, **options)
                break
            except InvalidStatus as exc:
                status = exc.response.status_code
                hint = " (wrong or missing token: --token-file)" if status == 401 else ""
                raise ServerError(f"{self.url}: the server refused the connection with HTTP {status}{hint}") from exc
            except ConnectionRefusedError as exc:
                if time.monotonic() > deadline:
                    raise ServerError(f"{self.url}: no server answered within {self.timeout:g} s ({exc})") from exc
                time.sleep(0.5)
            except OSError as exc:
                raise ServerError(f"{self.url}: cannot connect ({exc})") from exc
        self.metadata = unpackb(self._ws.recv(timeout=self.timeout))
        if self.metadata.get("type") != "metadata":
            raise ServerError(f"{self.url}: expected a metadata message first, got {self.metadata!r:.200}")

    def request(self, message: dict) -> dict:
        """Send one message, return its decoded reply (an ``error`` reply raises :class:`ServerError`).

        A connection lost on the way (a server restarted) is opened again and the message sent
        once more: the server keeps no state, so the answer is the same."""
        from websockets.exceptions import ConnectionClosed

        frame = packb(message)
        try:
            self._ws.send(frame)
            reply = unpackb(self._ws.recv(timeout=self.timeout))
        except (ConnectionClosed, ConnectionResetError, BrokenPipeError):
            self._connect()
            self._ws.send(frame)
            reply = unpackb(self._ws.recv(timeout=self.timeout))
        if reply.get("type") == "error":
            raise ServerError(f"{self.url}: {reply.get('error')}")
        return reply

    def predict(self, observation: Observation, instruction: str, step: int | None = None) -> RemotePrediction:
        step = self.decisions if step is None else step
        self._next_id += 1
        reply = self.request(observation_request(observation, instruction, step, self._next_id))
        pose = np.concatenate([np.asarray(reply["position"], np.float64), np.asarray(reply["quaternion"], np.float64)])
        action = Action(pose, bool(reply["gripper_open"]), bool(reply["collision_avoidance"]))
        return RemotePrediction(action, np.asarray(reply["stage_poses"]), bool(reply["clamped"]), reply["timing"])

    def infer(self, observation: Observation, instruction: str, step: int) -> Action:
        """The action for ``observation`` at decision ``step`` of its episode."""
        return self.predict(observation, instruction, step).action

    def reset(self) -> None:
        self.decisions = 0

    def select_action(self, observation: Observation, instruction: str) -> Action:
        action = self.infer(observation, instruction, self.decisions)
        self.decisions += 1
        return action

    def close(self) -> None:
        self._ws.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
