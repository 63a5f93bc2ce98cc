"""The colour-grounding probe's scenes and measures, against hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from experiments.language_grounding.probe import draw_scene, grasp_pose, grounding_metrics, training_batch
from experiments.rotation_probe.scenes import ScenePool
from vihe.geometry.se3 import pose_to_matrix
from vihe.sim.variations import CUBE_COLORS, MIN_GAP, PICK_COLOR_CUBE


def test_scenes_hold_the_four_cubes_apart_in_their_colours_and_are_seeded():
    a, b = draw_scene(torch.Generator().manual_seed(3)), draw_scene(torch.Generator().manual_seed(3))
    torch.testing.assert_close(a["points"], b["points"])
    xy = a["cubes"][:, :2]
    assert (torch.cdist(xy, xy) + torch.eye(4)).min() >= MIN_GAP
    for i, rgb in enumerate(CUBE_COLORS.values()):  # each cube's colour sits around its centre
        near = (a["points"][:, :2] - xy[i]).norm(dim=-1) < 0.015
        near &= a["points"][:, 2] > 0.01
        assert near.sum() > 20
        torch.testing.assert_close(a["colors"][near].mean(0), torch.tensor(rgb[:3]), atol=1e-5, rtol=0)


def test_the_target_is_the_named_cube_grasped_from_above_and_the_words_name_it():
    R = pose_to_matrix(grasp_pose(torch.tensor([0.1, 0.2, 0.02]), math.pi / 2)[None])[0]
    torch.testing.assert_close(R[:3, 3], torch.tensor([0.1, 0.2, 0.067]))  # the pre-grasp above it
    torch.testing.assert_close(R[:3, 2], torch.tensor([0.0, 0.0, -1.0]), atol=1e-6, rtol=0)  # fingers down
    torch.testing.assert_close(R[:3, 0], torch.tensor([0.0, 1.0, 0.0]), atol=1e-6, rtol=0)  # turned 90 degrees
    # A cube turned by 90 degrees (or 0, or -90) is the same cube: the same grasp; 100 degrees is 10 off it.
    for yaw in (0.0, -math.pi / 2, math.pi):
        torch.testing.assert_close(pose_to_matrix(grasp_pose(torch.zeros(3), yaw)[None])[0][:3, :3], R[:3, :3])
    x = pose_to_matrix(grasp_pose(torch.zeros(3), math.radians(100))[None])[0][:3, 0]
    assert math.degrees(math.atan2(float(x[1]), float(x[0]))) == pytest.approx(100.0, abs=1e-4)
    x = pose_to_matrix(grasp_pose(torch.zeros(3), math.radians(140))[None])[0][:3, 0]
    assert math.degrees(math.atan2(float(x[1]), float(x[0]))) == pytest.approx(50.0, abs=1e-4)
    b = training_batch(torch.Generator().manual_seed(0), 16)
    for text in b["instruction"]:
        k = next(i for i, v in enumerate(PICK_COLOR_CUBE) if text in v.training_instructions)
        assert f" {list(CUBE_COLORS)[k]} " in text
    assert len(set(b["instruction"])) > 4  # wordings and colours vary


def test_grounding_metrics_against_hand_computed_values():
    cubes = np.array([[[0.0, 0, 0], [0.2, 0, 0], [0, 0.2, 0], [0.2, 0.2, 0]]])
    # Answers: on cube 0 for instruction 0, 2 cm from cube 1, on cube 3 for instruction 2 (wrong),
    # and 5 cm from cube 3 for instruction 3 (nearest it, not within 3 cm).
    answers = np.array([[[0.0, 0, 0], [0.2, 0.02, 0], [0.2, 0.2, 0], [0.2, 0.25, 0]]])
    m = grounding_metrics(answers, cubes)
    assert m["named"] == 0.75 and m["within_3cm"] == 0.5
    assert m["spread_cm_median"] == round(100 * math.hypot(0.2, 0.25), 3)
    deaf = np.repeat(cubes[:, :1], 4, axis=1)  # the same answer whatever is said
    assert grounding_metrics(deaf, cubes) == {"named": 0.25, "within_3cm": 0.25, "spread_cm_median": 0.0}


def test_a_scene_pool_trains_on_its_scenes_only_with_any_colour_asked():
    g = torch.Generator().manual_seed(1)
    pool = ScenePool(draw_scene, 2, g)
    b = training_batch(torch.Generator().manual_seed(0), 12, pool)
    for points, pose in zip(b["points"], b["pose"]):
        which = [k for k, s in enumerate(pool.scenes) if torch.equal(points[: len(s["points"])], s["points"])]
        assert len(which) == 1  # every sample is one of the pool's scenes
        assert (pool.scenes[which[0]]["cubes"][:, :2] - pose[:2]).norm(dim=-1).min() < 1e-5  # aimed at one of its cubes
    assert len(set(b["instruction"])) > 2  # the same scenes, asked for different cubes
