"""The shipped policies load by name and still answer what they answered when they were shipped
(``scripts/freeze_reference.py`` froze that on a stored observation)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vihe.checkpoint import DEFAULT_PRETRAINED, available_pretrained
from vihe.data.native import NativeEpisode
from vihe.errors import VIHEError
from vihe.policies.factory import make_policy
from vihe.policies.vihe.policy import VIHEPolicy

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "pretrained"
REFERENCE = json.loads((FIXTURE / "reference.json").read_text())


def test_every_shipped_policy_has_a_reference_and_vihe_is_shipped():
    shipped = [f"pretrained:{n}" for n in available_pretrained()]
    assert f"pretrained:{DEFAULT_PRETRAINED}" in shipped
    assert sorted(REFERENCE) == sorted(shipped)


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_shipped_policy_reproduces_its_reference_prediction(name):
    episode = NativeEpisode(FIXTURE / "observation")
    policy = VIHEPolicy.from_pretrained(name, device="cpu")
    prediction = policy.predict(episode.observation(0), episode.instructions[0], step=0)
    expected = REFERENCE[name]
    assert len(prediction.stage_poses) == len(expected["stage_poses"])
    for got, want in zip(prediction.stage_poses, expected["stage_poses"], strict=True):
        np.testing.assert_allclose(got[:3], want[:3], atol=1e-4)  # metres
        # q and -q are the same rotation
        assert abs(float(np.dot(got[3:], want[3:]))) == pytest.approx(1.0, abs=1e-5)
    assert prediction.action.gripper_open == expected["gripper_open"]
    assert prediction.action.collision_avoidance == expected["collision_avoidance"]


def test_bare_pretrained_is_the_vihe_policy_and_unknown_names_are_refused():
    policy = make_policy("pretrained", device="cpu")
    assert policy.config.num_stages == VIHEPolicy.from_pretrained(f"pretrained:{DEFAULT_PRETRAINED}").config.num_stages
    with pytest.raises(VIHEError, match="no shipped policy named 'nope'"):
        VIHEPolicy.from_pretrained("pretrained:nope")
