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


def command_stops(commands: np.ndarray, dt: float, threshold: float = 0.05, min_gap: int = 4) -> list[int]:
    """Frames where a planned motion ends: local minima of the commanded joint speed below
    ``threshold`` (rad/s, the fastest joint), at least ``min_gap`` frames apart.

    A motion planner's time-parameterised path slows to (nearly) zero at its end, and the next one
    starts from there; the measured joints lag behind the command and may never come to rest in
    between (LiftPegUpright's lift, swing and lower run into one another), so the measured-velocity
    rule above misses those keyframes. ``commands``: ``(T, J)`` joint targets sent at each frame.
    """
    commands = np.asarray(commands, dtype=np.float64)
    if commands.ndim != 2:
        raise ShapeError(f"commands: expected (T, J), got {commands.shape}")
    if len(commands) < 3:
        return []
    speed = np.concatenate([[0.0], np.abs(np.diff(commands, axis=0)).max(axis=1) / dt])
    fastest_before = np.maximum.accumulate(speed)  # [i]: the fastest command up to frame i
    fastest_after = np.maximum.accumulate(speed[::-1])[::-1]  # [i]: from frame i on
    stops: list[int] = []
    for i in range(1, len(speed) - 1):
        moving_before = fastest_before[i - 1] > threshold  # a motion has happened before this frame
        minimum = speed[i] <= speed[i - 1] and speed[i] <= speed[i + 1] and speed[i] < threshold
        moving_after = fastest_after[i + 1] > threshold
        if minimum and moving_before and moving_after and (not stops or i - stops[-1] >= min_gap):
            stops.append(i)
    return stops


def merge_keyframes(keyframes: list[int], extra: list[int], min_gap: int = 4) -> list[int]:
    """``keyframes`` plus every frame of ``extra`` farther than ``min_gap`` frames from all of them."""
    merged = list(keyframes)
    for e in extra:
        if all(abs(e - k) > min_gap for k in merged):
            merged.append(e)
    return sorted(merged)
