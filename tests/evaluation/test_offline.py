"""Offline metrics: errors and accuracies computed from known predictions."""

from __future__ import annotations

import pytest
import torch

from vihe.data.pointcloud import DEFAULT_BOUNDS, DEFAULT_CAMERAS
from vihe.data.samples import SampleDataset, cache_episodes
from vihe.evaluation.offline import evaluate_offline, format_report
from vihe.geometry.se3 import compose_poses


class _KnownOffsetPolicy(torch.nn.Module):
    """Predicts the ground truth moved by a fixed offset per stage (2 cm + 20 deg, then 0.5 cm + 5 deg)."""

    def __init__(self, dataset):
        super().__init__()
        self.dataset = dataset
        action = type("A", (), {"test_time_yaws_deg": ()})()
        self.config = type("C", (), {"num_stages": 2, "action": action})()
        self.device = torch.device("cpu")
        self._calls = 0

    def act(self, points, colors, valid, proprio, instructions, num_stages=None, gripper_pose=None):
        B = points.shape[0]
        batch = self.dataset.batch(range(self._calls, self._calls + B), random_instruction=False)
        self._calls += B
        gt = batch["pose"]
        results = []
        for stage, (dx, deg) in enumerate(((0.02, 20.0), (0.005, 5.0))):
            half = torch.deg2rad(self.degrees(deg, batch["step"])) / 2
            delta = torch.zeros(B, 7)
            delta[:, 5], delta[:, 6] = torch.sin(half), torch.cos(half)
            pose = compose_poses(gt, delta)
            pose[:, 0] += dx
            logits = {
                "open": torch.nn.functional.one_hot(batch["open"], 2).float(),
                "collision": torch.nn.functional.one_hot(
                    1 - batch["collision"] if stage == 0 else batch["collision"], 2
                ).float(),
            }
            results.append(type("R", (), {"stage": stage, "pose": pose, "logits": logits})())
        return results

    def degrees(self, deg: float, step: torch.Tensor) -> torch.Tensor:
        """(B,) the turn of each sample's answer (``step``: its keyframe decisions before)."""
        return torch.full(step.shape, deg)


class _TurnGrowsWithDecision(_KnownOffsetPolicy):
    """Turns its k-th decision by (k + 1) times the stage's angle."""

    def degrees(self, deg, step):
        return deg * (step.double() + 1)


def _keyframes(episode_dir, cache_dir) -> SampleDataset:
    """The keyframe samples of one episode (three decisions)."""
    episodes = cache_episodes(
        [episode_dir],
        cameras=DEFAULT_CAMERAS,
        bounds=DEFAULT_BOUNDS,
        frame_stride=0,
        keyframes_only=True,
        cache_dir=cache_dir,
        progress=False,
    )
    return SampleDataset(episodes, max_points=1000)


def test_offline_metrics_from_known_errors(episode_dir, tmp_path):
    dataset = _keyframes(episode_dir, tmp_path)
    report = evaluate_offline(_KnownOffsetPolicy(dataset), dataset, batch_size=2, progress=False)
    assert report["samples"] == 3
    s0, s1 = report["stage0"], report["stage1"]
    assert s0["trans_err_cm_mean"] == pytest.approx(2.0, abs=1e-3) and s0["trans_err_cm_median"] == pytest.approx(
        2.0, abs=1e-3
    )
    assert s0["rot_err_deg_mean"] == pytest.approx(20.0, abs=1e-2)
    assert s1["trans_err_cm_mean"] == pytest.approx(0.5, abs=1e-3) and s1["rot_err_deg_mean"] == pytest.approx(
        5.0, abs=1e-2
    )
    assert s0["within_1cm_10deg"] == 0.0 and s1["within_1cm_10deg"] == 1.0
    assert s0["within_3mm_2.5deg"] == 0.0 and s1["within_3mm_2.5deg"] == 0.0  # 5 mm off at stage 1
    # the offsets turn about the gripper's own z (the fingers): all of the error is on that axis
    assert s0["rot_err_axes_deg_median"] == pytest.approx([0.0, 0.0, 20.0], abs=1e-3)
    assert s1["rot_err_axes_deg_p90"] == pytest.approx([0.0, 0.0, 5.0], abs=1e-3)
    assert s0["open_acc"] == 1.0 and s0["collision_acc"] == 0.0 and s1["collision_acc"] == 1.0
    table = format_report(report)
    assert "| stage0 | 2.000 |" in table and "3 keyframe samples" in table


def test_each_decision_of_an_episode_gets_its_own_figures(episode_dir, tmp_path):
    dataset = _keyframes(episode_dir, tmp_path)
    assert [dataset.decision(i) for i in range(len(dataset))] == [0, 1, 2]
    report = evaluate_offline(_TurnGrowsWithDecision(dataset), dataset, batch_size=2, progress=False)
    rows = report["stage0"]["by_decision"]
    assert [r["decision"] for r in rows] == [0, 1, 2] and [r["samples"] for r in rows] == [1, 1, 1]
    assert [r["rot_err_deg_median"] for r in rows] == pytest.approx([20.0, 40.0, 60.0], abs=1e-2)
    assert [r["rot_err_deg_mean"] for r in report["stage1"]["by_decision"]] == pytest.approx(
        [5.0, 10.0, 15.0], abs=1e-2
    )
    assert report["stage0"]["rot_err_deg_mean"] == pytest.approx(40.0, abs=1e-2)  # the three together
    assert all(r["trans_err_cm_median"] == pytest.approx(2.0, abs=1e-3) for r in rows)
