"""``vihe serve``: one policy behind a WebSocket server (binary frames, msgpack; ``vihe/1``).

One model serves every client. Inference runs in one worker thread off the event loop, so a slow
or silent client, or a long inference, never stalls the others' connections; requests are
answered in arrival order per connection. The server holds no state but the model: a client
sends its episode's ``step`` with every request, and a killed server loses nothing.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from http import HTTPStatus

import numpy as np

from vihe.errors import ConfigError, VIHEError
from vihe.serving.codec import CodecError, packb, quote, unpackb
from vihe.serving.protocol import (
    UNIT_TOLERANCE,
    Limits,
    ProtocolError,
    error_reply,
    metadata,
    parse_request,
    reply_id,
)

logger = logging.getLogger(__name__)
LOOPBACK = {"127.0.0.1", "::1", "localhost"}


@dataclass(frozen=True)
class SafetyLimits:
    """What the server does to an action before it leaves.

    Attributes:
        on_outside: ``clamp`` a position outside the workspace onto it, or ``refuse`` the request.
        max_translation: metres the action may move from the request's gripper position (None: any).
    """

    on_outside: str = "clamp"
    max_translation: float | None = None

    def __post_init__(self) -> None:
        if self.on_outside not in ("clamp", "refuse"):
            raise ConfigError(f"on_outside: expected clamp or refuse, got {self.on_outside!r}", param="on_outside")
        if self.max_translation is not None and not self.max_translation > 0:
            raise ConfigError(
                f"max_translation: expected metres > 0, got {self.max_translation}", param="max_translation"
            )


def check_answer(position: np.ndarray, quaternion: np.ndarray, stage_poses: np.ndarray) -> None:
    """Refuse (an ``action`` :class:`ProtocolError`) a policy answer a robot must not act on: a
    non-finite position, quaternion or stage pose, or a quaternion not of unit length."""
    if not (np.isfinite(position).all() and np.isfinite(quaternion).all() and np.isfinite(stage_poses).all()):
        raise ProtocolError(
            f"action: the policy's answer is not finite (position {quote(position.tolist())}, "
            f"quaternion {quote(quaternion.tolist())}); refused",
            "action",
        )
    norm = float(np.linalg.norm(quaternion))
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        raise ProtocolError(f"action: the policy's quaternion has norm {norm:.6f}, not 1; refused", "action")


def bearer_token(headers) -> str | None:
    """The token of an ``Authorization: Bearer <t>`` or openpi-client's ``Api-Key <t>`` header."""
    value = headers.get("Authorization")
    if not value:
        return None
    scheme, _, token = value.partition(" ")
    return token.strip() if scheme.lower() in ("bearer", "api-key") and token.strip() else None


class PolicyServer:
    """Serve ``policy`` (a :class:`~vihe.policies.vihe.policy.VIHEPolicy`) under ``name``.

    Args:
        token: the shared secret clients present; required to bind beyond the loopback.
        max_message_mb: larger frames close the connection with code 1009 (message too big).
    """

    def __init__(
        self,
        policy,
        name: str,
        host: str = "127.0.0.1",
        port: int = 8000,
        token: str | None = None,
        max_message_mb: float = 64.0,
        safety: SafetyLimits | None = None,
        limits: Limits | None = None,
    ) -> None:
        if host not in LOOPBACK and not token:
            raise ConfigError(f"host {host}: serving beyond this machine needs a token", param="host")
        if max_message_mb <= 0:
            raise ConfigError(f"max_message_mb: expected > 0, got {max_message_mb}", param="max_message_mb")
        self.policy, self.name, self.host, self.port, self.token = policy, name, host, port, token
        self.max_size = int(max_message_mb * 2**20)
        self.safety, self.limits = safety or SafetyLimits(), limits or Limits()
        self.config = policy.config
        self.metadata = packb(metadata(name, self.config))
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vihe-infer")
        self.served = 0

    # ------------------------------------------------------------------ HTTP: health and auth
    def _process_request(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "ok\n")
        if self.token is not None:
            given = bearer_token(request.headers)
            if given is None or not hmac.compare_digest(given.encode(), self.token.encode()):
                return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong token\n")
        return None

    # ------------------------------------------------------------------ one decision
    def reply(self, frame) -> dict:
        """The reply to one frame: an action, or an error naming the field (every
        :class:`~vihe.errors.VIHEError` becomes one). Anything else raised is a bug, left to the caller."""
        request_id = None
        try:
            if isinstance(frame, str):
                raise CodecError("expected a binary frame of msgpack, got a text frame")
            message = unpackb(frame)
            request_id = reply_id(message)
            return self.infer(message)
        except VIHEError as exc:
            return error_reply(str(exc), request_id, exc.param or "request")

    def infer(self, message) -> dict:
        """Answer one decoded message (in the worker thread); raises :class:`ProtocolError`.

        The answer is checked before it leaves: finite, a unit quaternion, inside the workspace
        (clamped or refused) and within ``max_translation``; otherwise an ``action`` error."""
        t0 = time.perf_counter()
        request = parse_request(
            message, self.config.workspace, self.config.data.cameras, self.limits, self.config.data.depth_median
        )
        t1 = time.perf_counter()
        prediction = self.policy.predict(request.observation, request.instruction, step=request.step)
        infer_ms = (time.perf_counter() - t1) * 1000
        action = prediction.action
        quaternion = np.asarray(action.quaternion, dtype=np.float64)
        stage_poses = np.stack(prediction.stage_poses).astype(np.float64)
        check_answer(np.asarray(action.position, dtype=np.float64), quaternion, stage_poses)
        position, clamped = self.safe_position(action.position, request.observation.gripper_pose[:3])
        return {
            "type": "action",
            "id": request.id,
            "position": position,
            "quaternion": quaternion,
            "gripper_open": bool(action.gripper_open),
            "collision_avoidance": bool(action.collision_avoidance),
            "stage_poses": stage_poses,
            "clamped": clamped,
            "timing": {"infer_ms": round(infer_ms, 3), "total_ms": round((time.perf_counter() - t0) * 1000, 3)},
        }

    def safe_position(self, position: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, bool]:
        """``position`` within the workspace (clamped, or refused with ``on_outside="refuse"``) and
        within ``max_translation`` of ``current``; and whether it was changed. A non-finite
        ``position`` is refused (``np.clip`` would pass its NaN through), and so is a bounded step
        from a ``current`` so far outside the workspace that it cannot reach it."""
        bounds = np.asarray(self.config.workspace, dtype=np.float64)
        position = np.asarray(position, dtype=np.float64)
        if not np.isfinite(position).all():
            raise ProtocolError(f"action: the predicted position {quote(position.tolist())} is not finite", "action")
        inside = np.clip(position, bounds[:3], bounds[3:])
        clamped = not np.array_equal(inside, position)
        if clamped and self.safety.on_outside == "refuse":
            raise ProtocolError(
                f"action: the predicted position {np.round(position, 4).tolist()} lies outside the workspace "
                f"{bounds.tolist()} (this server refuses such actions: on_outside=refuse)",
                "action",
            )
        step = inside - current
        limit = self.safety.max_translation
        if limit is not None and np.linalg.norm(step) > limit:
            inside, clamped = current + step * (limit / np.linalg.norm(step)), True
            if not ((inside >= bounds[:3] - 1e-9) & (inside <= bounds[3:] + 1e-9)).all():  # rounding
                raise ProtocolError(
                    f"gripper_pose: the gripper at {quote(np.round(current, 4).tolist())} is more than "
                    f"max_translation {limit:g} m from the workspace {bounds.tolist()}; no action inside it is allowed",
                    "gripper_pose",
                )
        return inside, clamped

    # ------------------------------------------------------------------ one connection
    async def _handler(self, websocket) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            await self._serve_connection(websocket)
        except ConnectionClosed:  # the client went away (mid-frame, or before its reply): nothing to do
            pass

    async def _serve_connection(self, websocket) -> None:
        await websocket.send(self.metadata)
        loop = asyncio.get_running_loop()
        async for frame in websocket:
            reply = await loop.run_in_executor(self._executor, self._reply_logged, frame)
            self.served += 1
            await websocket.send(packb(reply))

    def _reply_logged(self, frame) -> dict:
        """:meth:`reply`; a bug on the way is logged and answered (one bad request never ends the server)."""
        try:
            return self.reply(frame)
        except Exception as exc:
            logger.exception("inference failed")
            return error_reply(f"inference failed: {type(exc).__name__}: {quote(str(exc))}", None, "request")

    async def serve(self, ready: asyncio.Event | None = None, stop: asyncio.Event | None = None) -> None:
        """Serve until ``stop`` is set (or forever); ``ready`` is set once the port is bound."""
        from websockets.asyncio.server import serve

        async with serve(
            self._handler,
            self.host,
            self.port,
            process_request=self._process_request,
            max_size=self.max_size,
            compression=None,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]  # the one bound when port 0 was asked
            if ready is not None:
                ready.set()
            await (stop.wait() if stop is not None else asyncio.get_running_loop().create_future())
        self._executor.shutdown(wait=False, cancel_futures=True)

    async def start(self, stop: asyncio.Event | None = None) -> asyncio.Task:
        """Bind, then serve in a task (returned) until ``stop`` is set; a bind failure (the port
        taken, a wrong address) raises its ``OSError`` here instead of ending the task unseen."""
        ready = asyncio.Event()
        task = asyncio.create_task(self.serve(ready, stop))
        waiter = asyncio.create_task(ready.wait())
        await asyncio.wait([task, waiter], return_when=asyncio.FIRST_COMPLETED)
        if task.done():
            waiter.cancel()
            task.result()
        return task


class ServerThread:
    """A :class:`PolicyServer` running in a background thread (tests, notebooks): ``.url``,
    ``.stop()``; also a context manager."""

    def __init__(self, server: PolicyServer, timeout: float = 30.0) -> None:
        import threading

        self.server = server
        self._loop = asyncio.new_event_loop()
        self._started, self._error = threading.Event(), None
        self._thread = threading.Thread(target=self._run, name="vihe-serve", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout):
            raise TimeoutError("the policy server did not start")
        if self._error is not None:
            raise self._error

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)

        async def main() -> None:
            self._stop = asyncio.Event()
            task = await self.server.start(self._stop)  # a bind failure is raised in the starting thread
            self._started.set()
            await task

        try:
            self._loop.run_until_complete(main())
        except BaseException as exc:  # noqa: BLE001 - handed to the starting thread
            self._error = exc
            self._started.set()

    @property
    def url(self) -> str:
        return f"ws://{self.server.host}:{self.server.port}"

    def stop(self) -> None:
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(10)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
