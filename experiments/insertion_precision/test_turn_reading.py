"""The turn-reading measure: rigs turned about the fingers or the vertical, and the summary of
corrections, on hand-made poses and angles."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from experiments.insertion_precision.turn_reading import summary, turned_pose
from vihe.geometry.se3 import euler_to_matrix, make_transform, matrix_to_pose, pose_to_matrix


def tilted_pose(yaw_deg: float, tilt_deg: float) -> torch.Tensor:
    """A gripper pointing down, tilted by ``tilt_deg`` towards its own yaw (as PlugCharger's
    pre-grasp is), at (0.1, 0.2, 0.3): ``(1, 7)``."""
    euler = torch.tensor([[math.pi, -math.radians(tilt_deg), math.radians(yaw_deg)]])
    return matrix_to_pose(make_transform(euler_to_matrix(euler), torch.tensor([[0.1, 0.2, 0.3]])))


def approach_axis(pose: torch.Tensor) -> torch.Tensor:
    return pose_to_matrix(pose)[0, :3, 2]


def finger_axis(pose: torch.Tensor) -> torch.Tensor:
    return pose_to_matrix(pose)[0, :3, 0]


def azimuth_deg(v: torch.Tensor) -> float:
    return math.degrees(math.atan2(float(v[1]), float(v[0])))


def test_a_turn_about_the_fingers_keeps_the_approach_axis_and_one_about_the_vertical_turns_it():
    pose = tilted_pose(yaw_deg=20.0, tilt_deg=15.0)
    about_fingers = turned_pose(pose, 30.0, "gripper")
    about_vertical = turned_pose(pose, 30.0, "world")
    # both keep the position
    assert torch.allclose(about_fingers[:, :3], pose[:, :3]) and torch.allclose(about_vertical[:, :3], pose[:, :3])
    # the fingers' axis: at 20 degrees of azimuth before; a turn about the (downward) approach axis
    # of a 15-degree tilted gripper moves its azimuth by about 30 degrees, one about the vertical by exactly 30
    assert azimuth_deg(finger_axis(pose)) == pytest.approx(20.0, abs=1e-4)
    assert azimuth_deg(finger_axis(about_vertical)) == pytest.approx(50.0, abs=1e-4)
    assert abs(azimuth_deg(finger_axis(about_fingers)) - 20.0) > 25.0
    # the approach axis: unmoved by the turn about itself, turned 30 degrees about the vertical
    assert torch.allclose(approach_axis(about_fingers), approach_axis(pose), atol=1e-6)
    tilt_azimuth = azimuth_deg(approach_axis(pose))
    assert azimuth_deg(approach_axis(about_vertical)) == pytest.approx(tilt_azimuth + 30.0, abs=1e-4)
    # the tilt from the vertical is the same for both
    for turned in (about_fingers, about_vertical):
        assert float(-approach_axis(turned)[2]) == pytest.approx(math.cos(math.radians(15.0)), abs=1e-6)


def test_for_a_gripper_pointing_straight_down_the_two_turns_agree():
    pose = tilted_pose(yaw_deg=-35.0, tilt_deg=0.0)
    a, b = pose_to_matrix(turned_pose(pose, 40.0, "gripper")), pose_to_matrix(turned_pose(pose, -40.0, "world"))
    # pointing down, the fingers' axis is minus the vertical: +40 about one is -40 about the other
    assert torch.allclose(a, b, atol=1e-6)


def test_a_stage_that_undoes_every_turn_reads_them_whole_and_one_that_keeps_its_rig_reads_none():
    turns = [-40.0, -20.0, 0.0, 20.0, 40.0]
    t = np.asarray(turns)[:, None]
    read = summary(turns, np.repeat(-t, 3, axis=1))
    assert read["slope"] == pytest.approx(1.0)
    assert read["yaw_err_deg_median"] == pytest.approx(0.0)
    kept = summary(turns, np.zeros((5, 3)))
    assert kept["slope"] == pytest.approx(0.0)
    assert kept["yaw_err_deg_median"] == pytest.approx(20.0)  # errors 40, 20, 0, 20, 40 (three samples each)
    assert [row["yaw_err_deg_median"] for row in kept["by_turn"]] == pytest.approx([40.0, 20.0, 0.0, 20.0, 40.0])
    half = summary(turns, np.repeat(-t / 2, 2, axis=1))
    assert half["slope"] == pytest.approx(0.5)
    assert [row["correction_deg_mean"] for row in half["by_turn"]] == pytest.approx([20.0, 10.0, 0.0, -10.0, -20.0])


def test_corrections_wrap_at_180():
    out = summary([170.0], np.array([[-175.0, 175.0]]))
    # answered yaw against the demonstrated: 170 - 175 = -5, 170 + 175 = 345 = -15
    assert out["by_turn"][0]["yaw_err_deg_median"] == pytest.approx(10.0)
