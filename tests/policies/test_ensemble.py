"""The test-time ensemble over turned scenes: the turns, the consensus, and the policy with it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vihe.config import apply_overrides
from vihe.errors import ConfigError
from vihe.geometry.se3 import euler_to_quat, quat_angle
from vihe.policies.vihe.ensemble import INLIER_DEG, INLIER_METRES, consensus, turn_points, turn_poses, yaw_transforms
from vihe.policies.vihe.policy import VIHEPolicy


def _pose(xyz, yaw_deg, pitch_deg=180.0):
    q = euler_to_quat(torch.tensor([[math.radians(pitch_deg), 0.0, math.radians(yaw_deg)]], dtype=torch.float64))
    return torch.cat((torch.tensor([xyz], dtype=torch.float64), q), -1)[0]


def test_turns_are_about_the_vertical_axis_through_the_pivot():
    pivot = torch.tensor([0.1, -0.2, 0.3])
    T = yaw_transforms(pivot, [90.0, -30.0])
    moved = turn_points(torch.tensor([[[0.1, -0.2, 0.9], [1.1, -0.2, 0.3]]]), T)  # above the pivot; 1 m along +x
    torch.testing.assert_close(moved[:, 0], torch.tensor([[0.1, -0.2, 0.9]] * 2), atol=1e-6, rtol=0)
    torch.testing.assert_close(moved[0, 1], torch.tensor([0.1, 0.8, 0.3]), atol=1e-6, rtol=0)  # +x -> +y
    c, s = math.cos(math.radians(-30)), math.sin(math.radians(-30))
    torch.testing.assert_close(moved[1, 1], torch.tensor([0.1 + c, -0.2 + s, 0.3]), atol=1e-6, rtol=0)
    # a pose turned and turned back is itself; its yaw turned by the yaw
    pose = _pose([0.3, 0.0, 0.2], 10.0).float()[None].expand(2, 7)
    back = turn_poses(turn_poses(pose, T), torch.linalg.inv(T))
    torch.testing.assert_close(back[:, :3], pose[:, :3], atol=1e-6, rtol=0)
    assert float(quat_angle(back[:, 3:], pose[:, 3:]).max()) < 1e-3
    turned = turn_poses(pose, T)
    expected = torch.stack([_pose([0, 0, 0], 10.0 + y)[3:] for y in (90.0, -30.0)]).float()
    assert float(quat_angle(turned[:, 3:], expected).max()) < 1e-3


def test_consensus_averages_close_answers_and_leaves_out_the_ones_elsewhere():
    answers = torch.stack(
        [
            _pose([0.30, 0.00, 0.10], 10.0),
            _pose([0.31, 0.00, 0.10], 14.0),
            _pose([0.30, 0.01, 0.10], 12.0),
            _pose([0.50, 0.20, 0.10], 12.0),  # another object
            _pose([0.30, 0.00, 0.10], 102.0),  # the cube grasped 90 degrees off
        ]
    )
    answers[2, 3:] = -answers[2, 3:]  # q and -q: the same rotation
    open_p = torch.tensor([0.9, 0.8, 0.7, 0.0, 0.0])
    collision_p = torch.tensor([0.1, 0.2, 0.3, 1.0, 1.0])
    pose, open_prob, collision_prob, used = consensus(answers, open_p, collision_p)
    assert used.tolist() == [True, True, True, False, False]
    np.testing.assert_allclose(pose[:3].numpy(), [0.31 / 3 + 0.2, 0.01 / 3, 0.10], atol=1e-9)
    assert math.degrees(float(quat_angle(pose[None, 3:], _pose([0, 0, 0], 12.0)[None, 3:]))) < 0.01
    assert open_prob == pytest.approx(0.8) and collision_prob == pytest.approx(0.2)
    # one answer: itself; all answers apart: the medoid alone
    alone, *_ = consensus(answers[:1], open_p[:1], collision_p[:1])
    torch.testing.assert_close(alone, answers[0])
    apart = torch.stack([_pose([0.1 * k, 0, 0], 0.0) for k in range(3)])
    pose, _, _, used = consensus(apart, torch.ones(3), torch.ones(3))
    assert used.tolist() == [False, True, False] and float(pose[0]) == pytest.approx(0.1)
    assert INLIER_METRES < 0.1 and INLIER_DEG < 45


def test_a_policy_with_the_ensemble_of_the_unturned_scene_acts_as_without(tiny_config, episode_dir):
    """Yaw 0 is the scene again: the consensus of two equal answers is that answer."""
    from vihe.data.rlbench import RLBenchEpisode

    obs = RLBenchEpisode(episode_dir).observation(0, cameras=tuple(tiny_config.data.cameras))
    torch.manual_seed(0)
    plain = VIHEPolicy(tiny_config).eval()
    ensemble = VIHEPolicy(apply_overrides(tiny_config, ["action.test_time_yaws_deg=[0]"])).eval()
    ensemble.load_state_dict(plain.state_dict())
    a, b = plain.predict(obs, "open the top drawer"), ensemble.predict(obs, "open the top drawer")
    assert a.ensemble is None and b.ensemble["averaged"].tolist() == [True, True]
    np.testing.assert_allclose(b.action.pose[:3], a.action.pose[:3], atol=1e-5)
    assert abs(float(np.dot(b.action.pose[3:], a.action.pose[3:]))) == pytest.approx(1.0, abs=1e-6)
    assert b.action.gripper_open == a.action.gripper_open
    assert b.action.collision_avoidance == a.action.collision_avoidance
    # turned copies: every answer is a world pose, the action their consensus
    turned = VIHEPolicy(apply_overrides(tiny_config, ["action.test_time_yaws_deg=[-20,20]"])).eval()
    turned.load_state_dict(plain.state_dict())
    c = turned.predict(obs, "open the top drawer")
    assert c.ensemble["yaws_deg"] == [0.0, -20.0, 20.0] and c.ensemble["poses"].shape == (3, 7)
    np.testing.assert_allclose(c.ensemble["poses"][0], a.action.pose, atol=1e-5)
    used = c.ensemble["averaged"]
    np.testing.assert_allclose(c.action.pose[:3], c.ensemble["poses"][used, :3].mean(0), atol=1e-5)
    assert np.isclose(np.linalg.norm(c.action.quaternion), 1.0)


def test_offline_evaluation_reports_the_consensus(tiny_config, episode_dir, tmp_path):
    from vihe.data.samples import SampleDataset, cache_episodes
    from vihe.evaluation.offline import evaluate_offline, format_report

    cfg = apply_overrides(tiny_config, ["action.test_time_yaws_deg=[0,0]"])
    episodes = cache_episodes(
        [episode_dir],
        cameras=tuple(cfg.data.cameras),
        bounds=tuple(cfg.workspace),
        frame_stride=0,
        keyframes_only=True,
        cache_dir=tmp_path,
        progress=False,
    )
    dataset = SampleDataset(episodes, max_points=2000)
    torch.manual_seed(0)
    report = evaluate_offline(VIHEPolicy(cfg), dataset, batch_size=2, progress=False)
    last = report[f"stage{cfg.num_stages - 1}"]
    # the unturned scene three times: the consensus is the last stage's answer
    for key, value in report["ensemble"].items():
        if key == "by_decision":  # one row of figures per decision
            for row, expected in zip(value, last[key], strict=True):
                assert row == pytest.approx(expected, abs=1e-4), key
        else:
            assert value == pytest.approx(last[key], abs=1e-4), key
    assert "| ensemble |" in format_report(report)


def test_yaws_beyond_a_turn_are_refused(tiny_config):
    with pytest.raises(ConfigError, match="test_time_yaws_deg"):
        apply_overrides(tiny_config, ["action.test_time_yaws_deg=[400]"])
