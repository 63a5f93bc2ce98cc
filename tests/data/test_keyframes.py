import numpy as np
import pytest

from vihe.data.keyframes import discover_keyframes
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
