import numpy as np
import pytest

from vihe.data.keyframes import command_stops, discover_keyframes, merge_keyframes
from vihe.errors import ShapeError


def test_gripper_changes_and_end_are_keyframes():
    # moving all the time: only gripper changes and the last frame
    g = np.array([1, 1, 1, 0, 0, 0, 0, 1, 1, 1, 1, 1], dtype=float)
    v = np.ones((12, 7))
    assert discover_keyframes(g, v) == [3, 7, 11]


def test_stops_are_keyframes_with_buffer():
    g = np.ones(20)
    v = np.ones((20, 7))
    v[5:9] = 0.0  # arm rests for 4 frames: one stop, then the buffer suppresses the rest
    assert discover_keyframes(g, v) == [5, 19]
    assert discover_keyframes(g, v, stopped_buffer=1) == [5, 7, 19]


def test_threshold_and_adjacent_last_keyframes():
    g = np.ones(10)
    v = np.full((10, 7), 0.05)
    v[:, 0] = [1, 1, 1, 1, 1, 1, 1, 1, 0.05, 1]  # stop at 8 is the second to last: not a stop
    assert discover_keyframes(g, v) == [9]
    v2 = np.full((10, 7), 0.05)
    assert discover_keyframes(g, v2, stopping_delta=0.01) == [9]
    assert 9 in discover_keyframes(g, v2, stopping_delta=0.1)


def test_bad_shapes():
    with pytest.raises(ShapeError):
        discover_keyframes(np.ones(5), np.ones((4, 7)))


def _planned_moves(lengths, rest=0):
    """Joint commands of back-to-back moves, each with a trapezoid-like speed profile that slows to
    ~0 at its end and starts the next at once (as a planner's time-parameterised paths)."""
    q, out = np.zeros(7), [np.zeros(7)]
    for n in lengths:
        profile = np.sin(np.linspace(0, np.pi, n + 2)[1:-1])  # > 0 inside, ~0 at both ends
        for v in profile / profile.sum():
            q = q + v * 0.5
            out.append(q.copy())
        out.extend([q.copy()] * rest)
    return np.array(out)


def test_command_stops_are_the_ends_of_back_to_back_moves():
    commands = _planned_moves([20, 30, 25])
    stops = command_stops(commands, dt=0.05, threshold=0.3)
    # the end of the first move is frame 20 or 21 (the slow last step of one, the slow first of the next)
    assert len(stops) == 2 and abs(stops[0] - 20) <= 1 and abs(stops[1] - 50) <= 1
    assert command_stops(commands[:3], dt=0.05) == []  # too short to have a stop
    # the arm never rests in between: the measured-velocity rule sees only the end
    measured = np.full((len(commands), 7), 0.3)
    assert discover_keyframes(np.ones(len(commands)), measured, 0.02) == [len(commands) - 1]
    merged = merge_keyframes([len(commands) - 1], stops)
    assert merged == sorted(stops + [len(commands) - 1])
    assert merge_keyframes([10, 40], [12, 25, 43], min_gap=4) == [10, 25, 40]  # near ones are the same stop
    with pytest.raises(ShapeError):
        command_stops(np.ones(5), dt=0.05)
