"""The yaw-reading measure: circular correlation and wrapped errors on hand-made angles."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from experiments.insertion_precision.decision_yaw import circular_correlation, stage_summary, yaw_deg


def test_a_read_yaw_correlates_fully_and_an_unrelated_one_not():
    target = np.linspace(-60.0, 60.0, 41)
    assert circular_correlation(target, target) == pytest.approx(1.0)
    assert circular_correlation(target, target + 30.0) == pytest.approx(1.0)  # a constant offset is still read
    assert circular_correlation(target, -target) == pytest.approx(-1.0)
    assert circular_correlation(target, np.full_like(target, 10.0)) == 0.0  # one answer whatever the scene
    unrelated = np.random.default_rng(0).uniform(-180.0, 180.0, 2000)
    assert abs(circular_correlation(np.random.default_rng(1).uniform(-180.0, 180.0, 2000), unrelated)) < 0.1


def test_errors_wrap_at_180_and_answers_are_counted_in_5_degree_classes():
    summary = stage_summary(np.array([179.0, 0.0, 10.0]), np.array([-179.0, 4.0, 11.0]))
    assert summary["yaw_err_deg_median"] == pytest.approx(2.0)  # 2, 4, 1 degrees
    assert summary["distinct_answers_5deg"] == 3


def test_yaw_is_the_extrinsic_z_angle():
    half = math.radians(30.0) / 2
    quaternion = torch.tensor([[0.0, 0.0, math.sin(half), math.cos(half)]])  # xyzw: 30 degrees about z
    assert yaw_deg(quaternion) == pytest.approx([30.0])
