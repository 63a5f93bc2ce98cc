"""A point gripper reaching a goal, in NumPy: the environment interface without a simulator.

It exercises the env runner's own logic (episodes, records, errors, worker processes) in
milliseconds, and needs no sim extra. The gripper is a point that moves in straight lines inside
:data:`REACH_WORKSPACE`; the episode of a seed draws the start and the goal; the task is done with
the gripper closed within :data:`REACH_TOLERANCE_M` of the goal, which the instruction states
("... to (x, y, z) ...", metres). No cameras: observations carry the gripper's state only.
"""

from __future__ import annotations

import numpy as np

from vihe.data.observation import Observation
from vihe.errors import ConfigError
from vihe.policies.base import Action
from vihe.sim.env_base import EnvBase, MoveResult

REACH_TASKS = ("PointReach-v0",)
REACH_WORKSPACE = (np.array([-0.3, -0.3, 0.0]), np.array([0.3, 0.3, 0.5]))
"""Lower and upper corners (metres) of the box the point moves in."""
REACH_TOLERANCE_M = 0.01
STEP_M = 0.01
"""Longest control step of a move (metres)."""
IDENTITY_XYZW = np.array([0.0, 0.0, 0.0, 1.0])


class PointReachEnv(EnvBase):
    """``PointReach-v0``; ``image_size`` and ``video`` are accepted and unused (no cameras)."""

    rollout_exceptions = (FloatingPointError,)
    """A non-finite target would put the point's state at NaN: the integrator stops with
    ``FloatingPointError``, as a physics engine's blow-up ends an episode."""

    def __init__(self, task: str = "PointReach-v0", image_size: int = 0, video: bool = False) -> None:
        self.check_task(task)
        self.task = task
        self.position = np.zeros(3)
        self.goal = np.zeros(3)
        self.closed = False

    @classmethod
    def check_task(cls, task: str) -> None:
        if task not in REACH_TASKS:
            raise ConfigError(f"unknown task {task!r}; available: {', '.join(REACH_TASKS)}")

    @property
    def instruction(self) -> str:
        x, y, z = self.goal
        return f"move the gripper to ({x:.4f}, {y:.4f}, {z:.4f}) and close it"

    def reset(self, seed: int, observe: bool = True) -> None:
        rng = np.random.default_rng(seed)
        low, high = REACH_WORKSPACE
        self.position, self.goal = rng.uniform(low, high), rng.uniform(low, high)
        self.closed = False

    def observe(self) -> Observation:
        return Observation(
            cameras={}, gripper_pose=np.concatenate([self.position, IDENTITY_XYZW]), gripper_open=float(not self.closed)
        )

    def execute(self, action: Action) -> MoveResult:
        target = np.asarray(action.pose, dtype=np.float64)[:3]
        if not np.isfinite(target).all():
            raise FloatingPointError(f"PointReach: non-finite target {target.tolist()}")
        low, high = REACH_WORKSPACE
        steps = 0
        status = "ok" if ((target >= low) & (target <= high)).all() else "ik_failed"  # out of reach: no move
        if status == "ok":
            steps = max(1, int(np.ceil(np.linalg.norm(target - self.position) / STEP_M)))
            self.position = target.copy()
        self.closed = not action.gripper_open
        error = np.linalg.norm(self.position - target)
        return MoveResult(status, 0.0, steps, float(error * 1e3), 0.0)

    def settle(self) -> bool:
        return self.success()

    def success(self) -> bool:
        return self.closed and float(np.linalg.norm(self.position - self.goal)) < REACH_TOLERANCE_M

    def task_metrics(self) -> dict[str, float | list[float]]:
        return {
            "distance": round(float(np.linalg.norm(self.position - self.goal)), 5),
            "success": float(self.success()),
        }
