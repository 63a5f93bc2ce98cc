"""Keyframe discovery: PerAct's heuristic, on plain arrays so any data source can use it.

A frame ``i > 0`` is a keyframe when the gripper open state changes at ``i``, at the last frame,
or when the arm has *stopped*: every joint velocity within ``stopping_delta``, the gripper state
unchanged over frames ``i-2 .. i+1``, ``i`` not the second-to-last frame, and at least
``stopped_buffer`` frames since the previous stop. When the last two keyframes are adjacent the
second-to-last is dropped.
"""

from __future__ import annotations

import numpy as np

from vihe.errors import ShapeError


def discover_keyframes(
    gripper_open: np.ndarray,
    joint_velocities: np.ndarray,
    stopping_delta: float = 0.1,
    stopped_buffer: int = 4,
) -> list[int]:
    """Keyframe indices of one demonstration.

    Args:
        gripper_open: ``(T,)`` gripper open state per frame (compared for equality, as PerAct).
        joint_velocities: ``(T, J)`` arm joint velocities.
        stopping_delta: absolute velocity tolerance of a stop (PerAct: 0.1; ManiSkill needs less).
        stopped_buffer: frames after a stop during which no new stop is detected.
    """
    gripper_open = np.asarray(gripper_open)
    joint_velocities = np.asarray(joint_velocities)
    if gripper_open.ndim != 1:
        raise ShapeError(f"gripper_open: expected (T,), got {gripper_open.shape}")
    if joint_velocities.ndim != 2 or joint_velocities.shape[0] != gripper_open.shape[0]:
        raise ShapeError(f"joint_velocities: expected ({gripper_open.shape[0]}, J), got {joint_velocities.shape}")
    n = len(gripper_open)
    keyframes: list[int] = []
    buffer = 0
    previous_open = gripper_open[0] if n else None
    for i in range(n):
        # PerAct indexes i-1 and i-2 with Python's wrap-around at i < 2; kept for identical output.
        unchanged = i < n - 2 and (
            gripper_open[i] == gripper_open[i + 1]
            and gripper_open[i] == gripper_open[i - 1]
            and gripper_open[i - 2] == gripper_open[i - 1]
        )
        small_velocity = bool(np.all(np.abs(joint_velocities[i]) <= stopping_delta))
        stopped = buffer <= 0 and small_velocity and i != n - 2 and unchanged
        buffer = stopped_buffer if stopped else buffer - 1
        last = i == n - 1
        if i != 0 and (gripper_open[i] != previous_open or last or stopped):
            keyframes.append(i)
        previous_open = gripper_open[i]
    if len(keyframes) > 1 and keyframes[-1] - 1 == keyframes[-2]:
        keyframes.pop(-2)
    return keyframes
