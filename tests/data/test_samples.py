"""Keyframe samples, the preprocessing cache (real episodes), and PerAct's scene augmentation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vihe.data.augment import color_noise, scene_se3_augmentation
from vihe.data.pointcloud import DEFAULT_BOUNDS, DEFAULT_CAMERAS, fuse_point_cloud
from vihe.data.rlbench import RLBenchEpisode
from vihe.data.samples import SampleDataset, cache_episodes, episode_samples, shift_time
from vihe.geometry.se3 import quat_angle
from vihe.policies.vihe.processor_vihe import PROPRIO_TIME, proprioception, valid_inside_bounds


def test_episode_samples_start_frames_and_next_keyframes():
    specs = episode_samples([70, 85, 124], 125, 10)
    frames = [s.frame for s in specs]
    assert frames == sorted({0, 70, 85, *range(0, 124, 10)})
    by_frame = {s.frame: s for s in specs}
    assert by_frame[0].keyframe == 70 and by_frame[0].step == 0
    assert by_frame[70].keyframe == 85 and by_frame[70].step == 1
    assert by_frame[80].keyframe == 85 and by_frame[80].step == 1
    assert by_frame[120].keyframe == 124 and by_frame[120].step == 2
    assert [s.frame for s in episode_samples([70, 85, 124], 125, 10, keyframes_only=True)] == [0, 70, 85]
    assert episode_samples([], 10, 5) == []


def _cache(episode_dir, root, **kw):
    return cache_episodes(
        [episode_dir],
        cameras=DEFAULT_CAMERAS,
        bounds=DEFAULT_BOUNDS,
        frame_stride=kw.pop("stride", 40),
        cache_dir=root,
        progress=False,
        **kw,
    )


def test_cache_holds_the_fused_clouds_and_rlbench_actions(episode_dir, tmp_path):
    (cached,) = _cache(episode_dir, tmp_path)
    episode = RLBenchEpisode(episode_dir)
    assert [s["frame"] for s in cached.samples] == [0, 40, 70, 80, 85, 120]
    for i, s in enumerate(cached.samples):
        pts, cols = fuse_point_cloud(
            episode.observation(s["frame"], cameras=DEFAULT_CAMERAS), DEFAULT_CAMERAS, DEFAULT_BOUNDS
        )
        got_p, got_c = cached.cloud(i)
        np.testing.assert_array_equal(got_p, pts)
        np.testing.assert_allclose(got_c / 255.0, cols, atol=0.5 / 255)
        key = episode.states[s["keyframe"]]
        np.testing.assert_allclose(s["pose"], key.gripper_pose)
        assert s["open"] == key.gripper_open
        # RVT's rule: the collision flag recorded one frame before the keyframe.
        assert s["collision"] == 1.0 - episode.states[s["keyframe"] - 1].ignore_collisions
        np.testing.assert_allclose(s["gripper_pose"], episode.states[s["frame"]].gripper_pose)  # where it starts
    assert isinstance(cached.points, np.memmap)
    # A second call reuses the folder instead of decoding again.
    stamp = (cached.path / "points.npy").stat().st_mtime_ns
    (again,) = _cache(episode_dir, tmp_path)
    assert again.path == cached.path and (again.path / "points.npy").stat().st_mtime_ns == stamp
    # Other settings, other cache entry.
    (other,) = _cache(episode_dir, tmp_path, stride=0)
    assert other.path != cached.path and len(other) == 3


def test_cache_write_is_atomic(episode_dir, tmp_path, monkeypatch):
    from vihe.data import samples

    real_save = np.save
    calls = []

    def failing_save(path, array):
        calls.append(path)
        if len(calls) == 2:
            raise OSError("disk full")
        real_save(path, array)

    monkeypatch.setattr(samples.np, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        _cache(episode_dir, tmp_path)
    assert list(tmp_path.iterdir()) == []  # nothing half-written remains
    monkeypatch.setattr(samples.np, "save", real_save)
    (cached,) = _cache(episode_dir, tmp_path)
    assert json.loads((cached.path / "samples.json").read_text())["samples"]


def test_dataset_batches_are_padded_with_a_valid_mask(episode_dir, tmp_path):
    episodes = _cache(episode_dir, tmp_path)
    ds = SampleDataset(episodes, max_points=5000)
    batch = ds.batch([0, 3], torch.Generator().manual_seed(0))
    assert batch["points"].shape == (2, 5000, 3) and batch["valid"].all()
    assert batch["pose"].shape == (2, 7) and batch["proprio"].shape == (2, 4)
    assert batch["proprio"][0, 3] == 1.0  # episode time starts at 1
    expected = [episodes[0].samples[i]["gripper_pose"] for i in (0, 3)]
    torch.testing.assert_close(batch["gripper_pose"], torch.tensor(expected, dtype=torch.float32))
    full = SampleDataset(episodes, max_points=0).batch([0, 3])
    n0, n3 = len(episodes[0].cloud(0)[0]), len(episodes[0].cloud(3)[0])
    assert full["points"].shape[1] == max(n0, n3)
    assert full["valid"].sum(1).tolist() == [n0, n3]
    assert set(batch["instruction"]) <= set(RLBenchEpisode(episode_dir).instructions)


def test_scene_augmentation_moves_scene_and_action_together():
    g = torch.Generator().manual_seed(0)
    bounds = DEFAULT_BOUNDS
    lo, hi = torch.tensor(bounds[:3]), torch.tensor(bounds[3:])
    points = lo + (hi - lo) * torch.rand(4, 100, 3, generator=g)
    pose = torch.cat(
        (lo + (hi - lo) * (0.2 + 0.6 * torch.rand(4, 3, generator=g)), torch.tensor([[0, 0, 0, 1.0]] * 4)), -1
    )
    new_pts, new_pose, T = scene_se3_augmentation(points, pose, bounds, (0.125,) * 3, (0, 0, 45), g, pivot="workspace")
    # Distances between the action and every point are preserved (a rigid motion of both).
    torch.testing.assert_close(
        (new_pts - new_pose[:, None, :3]).norm(dim=-1), (points - pose[:, None, :3]).norm(dim=-1), atol=1e-5, rtol=1e-5
    )
    assert ((new_pose[:, :3] >= lo) & (new_pose[:, :3] <= hi)).all()
    angle = torch.rad2deg(quat_angle(new_pose[:, 3:], pose[:, 3:]))
    assert (angle <= 45 + 1e-3).all() and (angle > 0).any()
    # Yaw only: the z axis stays vertical.
    torch.testing.assert_close(T[:, 2, :3], torch.tensor([[0, 0, 1.0]] * 4), atol=1e-6, rtol=0)
    # An action at the border with no valid draw is left where it is.
    corner = pose.clone()
    corner[:, :3] = hi
    _, same, T_id = scene_se3_augmentation(points, corner, bounds, (0.125,) * 3, (0, 0, 45), g, tries=1)
    moved = (same[:, :3] - corner[:, :3]).norm(dim=-1) > 0
    assert ((same[moved, :3] <= hi + 1e-6).all()) and torch.allclose(
        T_id[~moved], torch.eye(4).expand(int((~moved).sum()), 4, 4)
    )


def test_scene_augmentation_pivots_about_the_action_and_turns_its_orientation():
    from vihe.geometry.se3 import pose_to_matrix, quat_to_matrix, transform_points

    g = torch.Generator().manual_seed(1)
    bounds = DEFAULT_BOUNDS
    lo, hi = torch.tensor(bounds[:3]), torch.tensor(bounds[3:])
    B = 64
    points = lo + (hi - lo) * torch.rand(B, 200, 3, generator=g)
    q = torch.nn.functional.normalize(torch.randn(B, 4, generator=g), dim=-1)
    pose = torch.cat((lo + (hi - lo) * (0.2 + 0.6 * torch.rand(B, 3, generator=g)), q), -1)
    limit = torch.tensor([0.1, 0.05, 0.02])
    new_pts, new_pose, T = scene_se3_augmentation(points, pose, bounds, tuple(limit.tolist()), (10, 20, 45), g)
    # The pivot is the action: it moves by exactly the translation drawn, within its limit.
    shift = new_pose[:, :3] - pose[:, :3]
    assert (shift.abs() <= limit + 1e-6).all() and (shift.abs() > 0.5 * limit).any(0).all()
    torch.testing.assert_close(transform_points(T, pose[:, None, :3])[:, 0] - pose[:, :3], shift, atol=1e-6, rtol=0)
    # The orientation turns by the same rotation as the points.
    R = T[:, :3, :3]
    torch.testing.assert_close(quat_to_matrix(new_pose[:, 3:]), R @ quat_to_matrix(pose[:, 3:]), atol=1e-5, rtol=0)
    torch.testing.assert_close(new_pts, transform_points(T, points), atol=1e-6, rtol=0)
    torch.testing.assert_close(pose_to_matrix(new_pose), T @ pose_to_matrix(pose), atol=1e-5, rtol=0)
    assert torch.rad2deg(torch.acos(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))).max() > 20
    # Re-cropping drops exactly what left the workspace.
    valid = valid_inside_bounds(new_pts, torch.ones(B, 200, dtype=torch.bool), bounds)
    inside = ((new_pts >= lo) & (new_pts <= hi)).all(-1)
    assert torch.equal(valid, inside) and not valid.all()


def test_the_training_augmentation_moves_the_gripper_with_its_scene():
    """``augment_batch``: the start frame's gripper pose takes the scene's transform, so where the
    gripper stands against the target (and the cloud) is unchanged; without it, it stays put."""
    from vihe.config import apply_overrides
    from vihe.geometry.se3 import pose_to_matrix
    from vihe.policies.vihe.configuration import load_config
    from vihe.training.loop import augment_batch

    g = torch.Generator().manual_seed(3)
    config = load_config("cpu-small")
    lo, hi = torch.tensor(config.workspace[:3]), torch.tensor(config.workspace[3:])
    B = 16

    def poses():
        q = torch.nn.functional.normalize(torch.randn(B, 4, generator=g), dim=-1)
        return torch.cat((lo + (hi - lo) * (0.3 + 0.4 * torch.rand(B, 3, generator=g)), q), -1)

    batch = {"points": lo + (hi - lo) * torch.rand(B, 50, 3, generator=g), "pose": poses(), "gripper_pose": poses()}
    before = {k: v.clone() for k, v in batch.items()}
    augment_batch(batch, config, torch.Generator().manual_seed(0))
    assert not torch.allclose(batch["gripper_pose"], before["gripper_pose"])

    def relative(b):
        return torch.linalg.inv(pose_to_matrix(b["gripper_pose"].double())) @ pose_to_matrix(b["pose"].double())

    torch.testing.assert_close(relative(batch), relative(before), atol=1e-5, rtol=0)
    torch.testing.assert_close(
        (batch["points"] - batch["gripper_pose"][:, None, :3]).norm(dim=-1),
        (before["points"] - before["gripper_pose"][:, None, :3]).norm(dim=-1),
        atol=1e-5,
        rtol=0,
    )
    off = {k: v.clone() for k, v in before.items()}
    augment_batch(off, apply_overrides(config, ["augmentation.scene=false"]), torch.Generator().manual_seed(0))
    assert torch.equal(off["gripper_pose"], before["gripper_pose"])


def test_time_jitter_moves_the_time_input_by_whole_decisions_within_its_range():
    """``augmentation.time_jitter=n``: each sample's time moves by k decisions, |k| <= n, every k
    drawn, clipped at the episode's ends; off, the batch and the generator are untouched."""
    from vihe.config import apply_overrides
    from vihe.policies.vihe.configuration import load_config
    from vihe.training.loop import augment_batch

    config = apply_overrides(load_config("cpu-small"), ["augmentation.scene=false"])
    M = config.data.max_keyframe_steps
    B = 400
    step = torch.randint(0, M, (B,), generator=torch.Generator().manual_seed(1))
    proprio = proprioception(torch.ones(B), torch.zeros(B, 2), step, M)
    batch = {"proprio": proprio.clone()}
    augment_batch(batch, apply_overrides(config, ["augmentation.time_jitter=2"]), torch.Generator().manual_seed(0))
    assert torch.equal(batch["proprio"][:, :PROPRIO_TIME], proprio[:, :PROPRIO_TIME])
    # back from time to decisions: every sample's shift is a whole number within +-2, clipped
    moved = (1.0 - batch["proprio"][:, PROPRIO_TIME]) * (M - 1) / 2.0
    assert torch.allclose(moved, moved.round(), atol=1e-4)
    shift = moved.round() - step
    inside = (step >= 2) & (step <= M - 3)
    assert set(shift[inside].long().tolist()) == {-2, -1, 0, 1, 2}
    assert ((moved.round() >= 0) & (moved.round() <= M - 1)).all()
    g = torch.Generator().manual_seed(0)
    off = {"proprio": proprio.clone()}
    augment_batch(off, config, g)
    assert torch.equal(off["proprio"], proprio)
    assert torch.equal(g.get_state(), torch.Generator().manual_seed(0).get_state())
    # a time already past the end (more decisions than max_keyframe_steps) stays where it was
    past = proprioception(torch.ones(2), torch.zeros(2, 2), torch.tensor([M + 3, M + 3]), M)
    shifted = shift_time(past, torch.tensor([0, -1]), M)
    assert shifted[0, PROPRIO_TIME] == past[0, PROPRIO_TIME]
    assert shifted[1, PROPRIO_TIME] > past[1, PROPRIO_TIME]


def test_color_noise_is_bounded_and_per_sample():
    g = torch.Generator().manual_seed(0)
    colors = torch.rand(8, 500, 3, generator=g)
    noisy = color_noise(colors, 0.1, g)
    assert noisy.min() >= 0 and noisy.max() <= 1
    diff = (noisy - colors).abs()
    assert diff.max() <= 0.1 + 1e-6 and diff.amax((1, 2)).std() > 0  # amplitudes differ per sample
    assert color_noise(colors, 0.0, g) is colors


def test_targets_outside_the_workspace_are_counted_and_a_wrong_workspace_is_named():
    from pathlib import Path

    from vihe.data.samples import EpisodeSamples, check_targets_in_bounds
    from vihe.errors import ConfigError

    def episode(positions):
        samples = [{"pose": [*p, 0, 0, 0, 1]} for p in positions]
        return EpisodeSamples(Path("e"), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(1), samples, ["x"], "e")

    rlbench = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)
    assert check_targets_in_bounds([episode([(0.2, 0.0, 0.8), (0.1, 0.1, 1.0)])], rlbench) == 0
    assert check_targets_in_bounds([episode([(0.2, 0.0, 0.8)]), episode([(0.1, 0.1, 1.7)])], rlbench) == 1
    with pytest.raises(ConfigError, match=r"2 of 3 training targets lie outside the workspace.*workspace=\["):
        check_targets_in_bounds([episode([(0.0, 0.0, 0.02), (0.1, 0.0, 0.1), (0.2, 0.0, 0.8)])], rlbench)


def test_decision_weights_draw_early_decisions_that_much_more_often(episode_dir, tmp_path):
    ds = SampleDataset(_cache(episode_dir, tmp_path, stride=10))
    decision = torch.tensor([ds.decision(i) for i in range(len(ds))])
    assert {0, 1, 2} <= set(decision.tolist())

    def gen():
        return torch.Generator().manual_seed(3)

    # no weights (or all 1) is the uniform draw of every earlier run, index for index
    uniform = torch.randint(len(ds), (64,), generator=gen())
    assert torch.equal(ds.draw(64, gen()), uniform) and torch.equal(ds.draw(64, gen(), (1.0, 1.0)), uniform)
    weights = (5.0, 2.0)
    drawn = ds.draw(200_000, gen(), weights)
    assert torch.equal(drawn, ds.draw(200_000, gen(), weights))
    # weights for decisions no episode has change nothing
    padded = weights + (1.0,) * (int(decision.max()) - 1) + (7.0,) * 40
    assert torch.equal(drawn, ds.draw(200_000, gen(), padded))
    w = torch.tensor([weights[d] if d < 2 else 1.0 for d in decision.tolist()], dtype=torch.float64)
    counts = torch.bincount(drawn, minlength=len(ds)).double()
    share = {k: float(counts[decision == k].sum() / len(drawn)) for k in (0, 1)}
    for k in (0, 1):
        assert abs(share[k] - float(w[decision == k].sum() / w.sum())) < 0.01
    # within a decision every sample alike: per sample, decision 0 five times and 1 twice a later one
    later = counts[decision >= 2].mean()
    assert abs(float(counts[decision == 0].mean() / later) - 5.0) < 0.3
    assert abs(float(counts[decision == 1].mean() / later) - 2.0) < 0.15


def test_indices_at_decision_are_the_samples_between_two_keyframes(episode_dir, tmp_path):
    (cached,) = _cache(episode_dir, tmp_path)
    ds = SampleDataset([cached])
    # frames 0, 40, 70, 80, 85, 120 against keyframes 70, 85, 124: a keyframe's own frame asks
    # for the next one, so 70 and 80 are the second decision
    assert [(s["frame"], s["keyframe"]) for s in cached.samples] == [
        (0, 70),
        (40, 70),
        (70, 85),
        (80, 85),
        (85, 124),
        (120, 124),
    ]
    assert ds.indices_at_decision(0) == [0, 1]
    assert ds.indices_at_decision(1) == [2, 3]
    assert ds.indices_at_decision(2) == [4, 5]
    assert ds.indices_at_decision(3) == []
