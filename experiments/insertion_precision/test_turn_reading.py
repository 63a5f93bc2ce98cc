"""The turn-reading measure: rigs turned about the fingers or the vertical, and the summary of
corrections, on hand-made poses and angles."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from experiments.insertion_precision.turn_reading import approach_tilt, read_turns, stage_readings, summary, turned_pose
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


def readings(turns, corrections):
    """:func:`stage_readings`' arrays for a stage that corrects its rig, turned by ``turns``, by
    ``corrections (T, N)`` about the same axis (demonstrated yaw 0, no roll or pitch error)."""
    t = np.asarray(turns, dtype=np.float64)[:, None]
    return {"correction": corrections, "yaw_error": t + corrections, "angle": np.abs(t + corrections)}


def test_a_stage_that_undoes_every_turn_reads_them_whole_and_one_that_keeps_its_rig_reads_none():
    turns = [-40.0, -20.0, 0.0, 20.0, 40.0]
    t = np.asarray(turns)[:, None]
    read = summary(turns, readings(turns, np.repeat(-t, 3, axis=1)))
    assert read["slope"] == pytest.approx(1.0)
    assert read["yaw_err_deg_median"] == pytest.approx(0.0)
    kept = summary(turns, readings(turns, np.zeros((5, 3))))
    assert kept["slope"] == pytest.approx(0.0)
    assert kept["yaw_err_deg_median"] == pytest.approx(20.0)  # errors 40, 20, 0, 20, 40 (three samples each)
    assert kept["angle_err_deg_median"] == pytest.approx(20.0)
    assert [row["yaw_err_deg_median"] for row in kept["by_turn"]] == pytest.approx([40.0, 20.0, 0.0, 20.0, 40.0])
    half = summary(turns, readings(turns, np.repeat(-t / 2, 2, axis=1)))
    assert half["slope"] == pytest.approx(0.5)
    assert [row["correction_deg_mean"] for row in half["by_turn"]] == pytest.approx([20.0, 10.0, 0.0, -10.0, -20.0])


def test_the_mean_correction_is_circular():
    zeros = np.zeros((1, 2))
    out = summary([0.0], {"correction": np.array([[179.0, -179.0]]), "yaw_error": zeros, "angle": zeros})
    assert abs(out["by_turn"][0]["correction_deg_mean"]) == pytest.approx(180.0)  # not the arithmetic 0


@pytest.mark.parametrize("frame", ["gripper", "world"])
def test_readings_of_a_stage_that_answers_the_demonstration_and_of_one_that_keeps_its_rig(frame):
    gt = tilted_pose(yaw_deg=25.0, tilt_deg=15.0)
    R_gt = pose_to_matrix(gt)[:, :3, :3]
    R_rig = pose_to_matrix(turned_pose(gt, 30.0, frame))[:, :3, :3]
    answered = stage_readings(R_rig, R_gt, R_gt, frame)
    assert answered["correction"] == pytest.approx([-30.0], abs=1e-3)
    assert answered["yaw_error"] == pytest.approx([0.0], abs=1e-3)
    assert answered["angle"] == pytest.approx([0.0], abs=0.05)
    kept = stage_readings(R_rig, R_rig, R_gt, frame)
    assert kept["correction"] == pytest.approx([0.0], abs=1e-3)
    assert kept["yaw_error"] == pytest.approx([30.0], abs=1e-3)
    assert kept["angle"] == pytest.approx([30.0], abs=0.05)  # a turn about one axis: its angle is the whole angle


class StageAnswering:
    """A stand-in for a policy's ``run_stages``: every in-hand stage answers ``answer``
    (``mode="truth"``) or its rig's own pose (``mode="rig"``)."""

    def __init__(self, answer: torch.Tensor, mode: str):
        self.answer, self.mode = answer, mode
        self.config = SimpleNamespace(num_stages=3)
        self.windows = []

    def encode_language(self, instructions):
        return torch.zeros(len(instructions), 1, 4)

    def proprio_input(self, proprio, _gripper_pose):
        return proprio

    def run_stages(self, points, colors, valid, proprio, language, num_stages, next_rig_pose, predict, target_position):
        self.windows.append(target_position)
        results = [SimpleNamespace(stage=0, pose=self.answer)]
        for stage in range(1, num_stages):
            rig = next_rig_pose(stage, results[-1])
            results.append(SimpleNamespace(stage=stage, pose=self.answer if self.mode == "truth" else rig))
        return results


@pytest.mark.parametrize("frame", ["gripper", "world"])
def test_read_turns_attaches_every_rig_at_the_turned_demonstration(frame):
    gt = torch.cat([tilted_pose(yaw_deg=yaw, tilt_deg=15.0) for yaw in (-30.0, 10.0)])
    batch = {"points": None, "colors": None, "valid": None, "proprio": torch.zeros(2, 4), "instruction": ["a", "b"]}
    batch["pose"] = gt
    turns = [-20.0, 0.0, 40.0]
    undone = read_turns(StageAnswering(gt, "truth"), batch, turns, "decoded", frame)
    assert sorted(undone) == [1, 2]
    for stage in (1, 2):
        assert undone[stage]["correction"] == pytest.approx(np.repeat([[20.0], [0.0], [-40.0]], 2, 1), abs=1e-3)
        assert undone[stage]["yaw_error"] == pytest.approx(np.zeros((3, 2)), abs=1e-3)
    policy = StageAnswering(gt, "rig")
    kept = read_turns(policy, batch, turns, "truth", frame)
    assert kept[2]["correction"] == pytest.approx(np.zeros((3, 2)), abs=1e-3)
    assert kept[2]["yaw_error"] == pytest.approx(np.repeat([[-20.0], [0.0], [40.0]], 2, 1), abs=1e-3)
    assert all(torch.equal(w, gt[:, :3]) for w in policy.windows)  # windows at the demonstrated position


def test_the_tilt_of_poses_that_lean_towards_their_yaw_and_of_ones_turned_about_the_fingers():
    poses = torch.cat([tilted_pose(yaw, 15.0) for yaw in (-50.0, 0.0, 35.0)])
    tilt = approach_tilt(poses)
    assert tilt["tilt_deg_median"] == pytest.approx(15.0, abs=1e-3)
    assert tilt["tilt_deg_range"] == pytest.approx([15.0, 15.0], abs=1e-3)
    assert tilt["tilted_poses"] == 3
    assert tilt["tilt_direction_minus_finger_yaw_deg_mean"] == pytest.approx(0.0, abs=1e-3)
    assert tilt["tilt_direction_minus_finger_yaw_deg_circular_std"] == pytest.approx(0.0, abs=0.1)
    # turned about the fingers by 30 degrees, the approach axis stays: the tilt no longer follows the yaw
    turned = approach_tilt(turned_pose(poses, 30.0, "gripper"))
    assert turned["tilt_deg_median"] == pytest.approx(15.0, abs=1e-3)
    assert abs(turned["tilt_direction_minus_finger_yaw_deg_mean"]) > 25.0
    # about the vertical, it turns with the fingers
    world = approach_tilt(turned_pose(poses, 30.0, "world"))
    assert world["tilt_direction_minus_finger_yaw_deg_mean"] == pytest.approx(0.0, abs=1e-3)


def test_a_tilt_away_from_the_fingers_is_one_offset_of_180_not_a_spread():
    # leaning against its yaw (offset +-180): the circular mean stays at 180 and the spread at 0
    poses = torch.cat([tilted_pose(yaw, -15.0) for yaw in (-50.0, 0.0, 35.0)])
    tilt = approach_tilt(poses)
    assert abs(tilt["tilt_direction_minus_finger_yaw_deg_mean"]) == pytest.approx(180.0, abs=1e-3)
    assert tilt["tilt_direction_minus_finger_yaw_deg_circular_std"] == pytest.approx(0.0, abs=0.1)


def test_poses_pointing_straight_down_have_no_tilt_direction():
    tilt = approach_tilt(torch.cat([tilted_pose(yaw, 0.0) for yaw in (-50.0, 35.0)]))
    assert tilt["tilt_deg_median"] == pytest.approx(0.0, abs=1e-3)
    assert tilt["tilted_poses"] == 0 and "tilt_direction_minus_finger_yaw_deg_mean" not in tilt
