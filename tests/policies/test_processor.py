"""Observation -> model inputs (``VIHEProcessor.preprocess``) on a stored ManiSkill observation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from vihe.config import apply_overrides
from vihe.data.native import NativeEpisode
from vihe.errors import VIHEError
from vihe.policies.vihe.configuration import load_config
from vihe.policies.vihe.processor_vihe import VIHEProcessor

OBSERVATION = Path(__file__).resolve().parents[1] / "fixtures" / "pretrained" / "observation"
MANISKILL = [
    "workspace=[-0.45,-0.5,-0.05,0.55,0.5,0.95]",
    'data.cameras=["front","left_shoulder","right_shoulder","overhead","wrist"]',
]


@pytest.fixture(scope="module")
def observation():
    return NativeEpisode(OBSERVATION).observation(0)


def test_preprocess_crops_subsamples_and_encodes_proprioception(observation):
    config = apply_overrides(load_config("cpu-small"), [*MANISKILL, "data.max_points=3000"])
    processor = VIHEProcessor(config)
    first = processor.preprocess(observation, "pick up the red cube", step=0, device="cpu")
    lo, hi = np.array(config.workspace[:3]), np.array(config.workspace[3:])
    points = first.points[0].numpy()
    assert first.points.shape == (1, 3000, 3) and first.colors.shape == (1, 3000, 3)
    assert ((points >= lo - 1e-6) & (points <= hi + 1e-6)).all()
    # each kept point keeps its own pixel's colour, scaled to [0, 1]: the pixel it was back-projected from
    source = {}
    for name in config.data.cameras:
        view = observation.cameras[name]
        world = view.camera.depth_to_world(view.depth).reshape(-1, 3).astype(np.float32)
        source.update(zip(map(bytes, world), view.rgb.reshape(-1, 3)))
    pixels = np.stack([source[bytes(p)] for p in points]).astype(np.float64)
    np.testing.assert_allclose(first.colors[0].numpy() * 255.0, pixels, atol=1e-3)
    assert len(np.unique(pixels, axis=0)) > 10  # a scene of many colours, not one
    # open, both finger joints, then time: +1 at the first decision, -1 at the last allowed one
    expected = [1.0, *observation.gripper_joint_positions, 1.0]
    torch.testing.assert_close(first.proprio[0].double(), torch.tensor(expected, dtype=torch.float64))
    last = processor.preprocess(observation, "x", step=config.data.max_keyframe_steps - 1, device="cpu")
    assert float(last.proprio[0, 3]) == pytest.approx(-1.0)
    # the current gripper pose, for policies that read it (network.gripper_pose_input)
    torch.testing.assert_close(first.gripper_pose[0].double(), torch.from_numpy(observation.gripper_pose).double())
    # the subsample is fixed: the same observation gives the same inputs
    again = processor.preprocess(observation, "pick up the red cube", step=0, device="cpu")
    torch.testing.assert_close(again.points, first.points)


def test_preprocess_names_an_empty_workspace(observation):
    far_away = apply_overrides(load_config("cpu-small"), [MANISKILL[1], "workspace=[10,10,10,11,11,11]"])
    with pytest.raises(VIHEError, match="no point inside the workspace"):
        VIHEProcessor(far_away).preprocess(observation, "x", step=0, device="cpu")
