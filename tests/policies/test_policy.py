"""The VIHE policy: targets and decoding agree, every ablation switch does what it says,
training and acting share the stage loop, persistence round-trips."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from vihe.config import apply_overrides
from vihe.errors import VIHEError
from vihe.geometry.se3 import euler_to_quat, quat_angle, quat_to_matrix
from vihe.policies.vihe.policy import StageResult, VIHEPolicy
from vihe.rendering.rigs import stage_rig


def _random_poses(B, seed, workspace):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(workspace[:3]), torch.tensor(workspace[3:])
    xyz = lo + (hi - lo) * (0.25 + 0.5 * torch.rand(B, 3, generator=g))
    q = euler_to_quat((torch.rand(B, 3, generator=g) * 2 - 1) * torch.tensor([3.0, 1.4, 3.0]))
    return torch.cat((xyz, q.float()), -1)


def _stages_at_their_targets(policy, gt, seed, sharpness=10.0):
    """Every stage with its rig placed as in training and its heads set to its own training
    targets (heatmap log-probabilities, one-hot rotation logits): yields ``(stage, result, targets)``."""
    cfg, B = policy.config, gt.shape[0]
    place = policy.in_hand_rig_pose(gt, torch.Generator().manual_seed(seed))
    previous, S = None, cfg.rig.image_size
    for stage in range(cfg.num_stages):
        rig_pose = None if stage == 0 else place(stage, previous)
        T, half = policy.rig_frame(stage, rig_pose, B)
        cams = stage_rig(policy.workspace, cfg.rig, stage, rig_pose, B)
        result = StageResult(stage, cams, None, T, half, policy.reference_rotation(stage, rig_pose, B), None, {})
        targets = policy.stage_targets(result, gt)
        result.heatmap = torch.log(targets["heatmap"].view(B, 5, S, S) + 1e-8)
        result.logits = {"rotation": torch.nn.functional.one_hot(targets["rotation"], 72).float() * sharpness}
        yield stage, result, targets
        previous = result


@pytest.mark.parametrize(
    "overrides",
    [
        [],
        ["rig.rotate_with_gripper=false"],
        ["rig.in_hand_placement=outside_in"],
        ["action.relative_refinement=false"],
        ["rig.zoom=1"],
    ],
)
def test_decoding_the_training_targets_gives_back_the_ground_truth(tiny_config, overrides):
    """One-hot logits at the targets of every stage decode to the target pose, within a grid
    cell and a rotation bin: the loss and the decoder use the same geometry."""
    cfg = apply_overrides(tiny_config, overrides + ["network.candidate_resolution=32"])
    policy = VIHEPolicy(cfg)
    gt = _random_poses(6, 0, cfg.workspace)
    for _stage, result, targets in _stages_at_their_targets(policy, gt, seed=1):
        assert targets["visible"].any(-1).all(), "every stage must see its target"
        pose = policy.stage_pose(result)
        cell = 2 * result.half_size / policy.candidate_resolution()
        assert (pose[:, :3] - gt[:, :3]).norm(dim=-1).max() <= cell * 3**0.5 / 2 + 1e-4
        assert torch.rad2deg(quat_angle(pose[:, 3:], gt[:, 3:])).max() < 5.0


def test_ablation_switches_change_the_in_hand_rig(tiny_config):
    B = 2
    gt = _random_poses(B, 3, tiny_config.workspace)

    def rig(overrides, stage=1):
        p = VIHEPolicy(apply_overrides(tiny_config, overrides))
        T, half = p.rig_frame(stage, gt, B)
        return p, T, half, stage_rig(p.workspace, p.config.rig, stage, gt, B), p.reference_rotation(stage, gt, B)

    base, T, half, cams, R_ref = rig([])
    ws_half = base.workspace.half_size
    assert half == pytest.approx(ws_half / 2) and rig([], 2)[2] == pytest.approx(ws_half / 4)
    torch.testing.assert_close(T[:, :3, 3], gt[:, :3])
    # turns with the gripper: the gripper's rotation, then 180 degrees about its x (the approach frame)
    from vihe.geometry.se3 import quat_to_matrix

    flip_x = torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    torch.testing.assert_close(T[:, :3, :3], quat_to_matrix(gt[:, 3:]) @ flip_x, atol=1e-6, rtol=0)
    torch.testing.assert_close(
        cams.T_world_cam[:, :, :3, 3], gt[:, None, :3].expand(B, 5, 3)
    )  # inside-out: at the gripper
    _, _, half_nozoom, cams_nozoom, _ = rig(["rig.zoom=1"])
    assert half_nozoom == pytest.approx(ws_half)
    torch.testing.assert_close(cams_nozoom.half_extent, torch.full((B, 5), ws_half))
    _, T_fixed, _, _, _ = rig(["rig.rotate_with_gripper=false"])
    torch.testing.assert_close(T_fixed[:, :3, :3], torch.eye(3).expand(B, 3, 3))
    _, _, _, cams_out, _ = rig(["rig.in_hand_placement=outside_in"])
    assert torch.allclose(cams_out.far, 2 * cams.far) and not torch.allclose(cams_out.T_world_cam, cams.T_world_cam)
    _, _, _, _, R_abs = rig(["action.relative_refinement=false"])
    torch.testing.assert_close(R_abs, torch.eye(3).expand(B, 3, 3))
    assert not torch.allclose(R_ref, R_abs)


def _fake_batch(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(cfg.workspace[:3]), torch.tensor(cfg.workspace[3:])
    points = lo + (hi - lo) * torch.rand(B, 3000, 3, generator=g)
    return {
        "points": points,
        "colors": torch.rand(B, 3000, 3, generator=g),
        "valid": torch.ones(B, 3000, dtype=torch.bool),
        "proprio": torch.rand(B, 4, generator=g),
        "pose": _random_poses(B, seed, cfg.workspace),
        "gripper_pose": _random_poses(B, seed + 1, cfg.workspace),
        "open": torch.tensor([0, 1])[:B],
        "collision": torch.tensor([1, 0])[:B],
        "language": torch.randn(B, cfg.language.max_tokens, cfg.language.embedding_dim, generator=g),
    }


@pytest.mark.parametrize(
    "overrides,stages",
    [
        ([], 3),
        (["num_stages=1", "inference_stages=1"], 1),
        (["num_stages=2", "inference_stages=2"], 2),
        (["network.rig_pose_input=true"], 3),
        (["action.rotation_feature_weights=location"], 3),
        (["action.rotation_label_sigma_deg=5"], 3),
        (["network.xyz_frame=world"], 3),
        (["network.gripper_pose_input=true"], 3),
    ],
)
def test_forward_gives_a_loss_per_stage_and_gradients_everywhere(tiny_config, overrides, stages):
    cfg = apply_overrides(tiny_config, overrides)
    policy = VIHEPolicy(cfg)
    loss, info = policy(_fake_batch(cfg), generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(loss)
    assert {k.split("/")[0] for k in info if "/" in k} == {f"stage{s}" for s in range(stages)}
    loss.backward()
    missing = [n for n, p in policy.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing


def test_without_the_time_input_the_decision_does_not_depend_on_the_time(tiny_config):
    """``network.time_input=false``: the time entry is 0 for training and acting alike (one
    place, ``proprio_input``), so two times give the same logits; on, they differ."""
    from vihe.policies.vihe.processor_vihe import PROPRIO_TIME

    b = _fake_batch(tiny_config)
    later = b["proprio"].clone()
    later[:, PROPRIO_TIME] -= 0.5
    for on in (True, False):
        torch.manual_seed(0)
        policy = VIHEPolicy(apply_overrides(tiny_config, [f"network.time_input={str(on).lower()}"])).eval()
        args = (b["points"], b["colors"], b["valid"])
        first = policy.act(*args, b["proprio"], b["language"], gripper_pose=b["gripper_pose"])
        second = policy.act(*args, later, b["language"], gripper_pose=b["gripper_pose"])
        for r1, r2 in zip(first, second, strict=True):
            assert torch.allclose(r1.logits["rotation"], r2.logits["rotation"]) is not on, f"time_input={on}"
        if not on:
            features = policy.proprio_input(later, None)
            assert (features[:, PROPRIO_TIME] == 0).all()
            torch.testing.assert_close(features[:, :PROPRIO_TIME], later[:, :PROPRIO_TIME])


def test_the_gripper_pose_input_changes_the_decision_only_when_switched_on(tiny_config):
    """With ``network.gripper_pose_input`` the same scene under two gripper poses gives different
    logits at every stage; without it the pose is ignored; a policy that needs it names it."""
    b = _fake_batch(tiny_config)
    elsewhere = _random_poses(2, 7, tiny_config.workspace)
    for on in (False, True):
        torch.manual_seed(0)
        policy = VIHEPolicy(apply_overrides(tiny_config, [f"network.gripper_pose_input={str(on).lower()}"])).eval()
        args = (b["points"], b["colors"], b["valid"], b["proprio"], b["language"])
        first, second = policy.act(*args, gripper_pose=b["gripper_pose"]), policy.act(*args, gripper_pose=elsewhere)
        for r1, r2 in zip(first, second):
            same = torch.allclose(r1.logits["rotation"], r2.logits["rotation"])
            assert same is not on, f"stage {r1.stage}: gripper_pose_input={on}"
        if on:
            with pytest.raises(VIHEError, match="gripper_pose"):
                policy.act(*args)
            with pytest.raises(VIHEError, match=r"gripper_pose: expected \(2, 7\)"):
                policy.act(*args, gripper_pose=elsewhere[:1])
            # the input is the pose as rotation matrix and position in workspace units
            features = policy.proprio_input(b["proprio"], elsewhere)
            torch.testing.assert_close(features[:, :4], b["proprio"])
            R = quat_to_matrix(elsewhere[:, 3:])
            torch.testing.assert_close(features[:, 4:13], R.flatten(1), atol=1e-6, rtol=0)
            center = torch.tensor(policy.workspace.center)
            torch.testing.assert_close(features[:, 13:], (elsewhere[:, :3] - center) / policy.workspace.half_size)


def test_training_places_in_hand_rigs_near_the_ground_truth_and_acting_at_the_prediction(tiny_config):
    cfg = tiny_config
    policy = VIHEPolicy(cfg).eval()
    batch = _fake_batch(cfg)
    gt = batch["pose"]
    place = policy.in_hand_rig_pose(gt, torch.Generator().manual_seed(0))
    for stage, limit in ((1, 0.1), (2, 0.05)):
        pose = place(stage, None)
        assert (pose[:, :3] - gt[:, :3]).abs().max() <= limit + 1e-6
        assert torch.rad2deg(quat_angle(pose[:, 3:], gt[:, 3:])).max() <= 45 + 1e-3
    off = VIHEPolicy(apply_overrides(cfg, ["augmentation.in_hand=false"]))
    torch.testing.assert_close(off.in_hand_rig_pose(gt, None)(1, None), gt)
    results = policy.run_stages(
        batch["points"],
        batch["colors"],
        batch["valid"],
        batch["proprio"],
        batch["language"],
        3,
        lambda s, prev: prev.pose,
    )
    for prev, cur in itertools.pairwise(results):
        torch.testing.assert_close(cur.T_world_rig[:, :3, 3], prev.pose[:, :3])


def test_location_weights_pool_at_the_ground_truth_in_training_and_at_the_prediction_when_acting(tiny_config):
    """``rotation_feature_weights=location``: acting pools each stage's features at the position
    that stage decodes, so running the training path with that position as the target gives the
    acting logits exactly; a different target changes them, and the heatmap default ignores it."""
    cfg = apply_overrides(tiny_config, ["action.rotation_feature_weights=location"])
    torch.manual_seed(0)
    policy = VIHEPolicy(cfg).eval()
    b = _fake_batch(cfg, B=2, seed=4)
    args = (b["points"], b["colors"], b["valid"], b["proprio"], b["language"], 1, lambda s, prev: prev.pose)
    acted = policy.run_stages(*args)[0]
    decoded = acted.pose[:, :3]
    as_target = policy.run_stages(*args, target_position=decoded)[0]
    torch.testing.assert_close(as_target.logits["rotation"], acted.logits["rotation"])
    elsewhere = policy.run_stages(*args, target_position=b["pose"][:, :3])[0]
    assert (elsewhere.logits["rotation"] - acted.logits["rotation"]).abs().max() > 1e-4
    plain = VIHEPolicy(tiny_config).eval()
    plain.load_state_dict(policy.state_dict())
    a = plain.run_stages(*args)[0].logits["rotation"]
    torch.testing.assert_close(plain.run_stages(*args, target_position=decoded)[0].logits["rotation"], a)


@pytest.mark.parametrize("frame", ["rig", "world"])
def test_xyz_channels_are_in_the_frame_the_switch_names(tiny_config, frame):
    """``network.xyz_frame``: every drawn pixel's xyz channels are its point in the rig frame over
    the stage's half size (``rig``) or in workspace units at every stage (``world``); stage 0 is
    the same either way."""
    from vihe.geometry.se3 import transform_points

    cfg = apply_overrides(tiny_config, [f"network.xyz_frame={frame}"])
    policy = VIHEPolicy(cfg).eval()
    b = _fake_batch(cfg, B=2, seed=4)
    seen, forward = [], policy.network.forward_stage
    policy.network.forward_stage = lambda stage, inputs, *rest: seen.append(inputs) or forward(stage, inputs, *rest)
    args = (b["points"], b["colors"], b["valid"], b["proprio"], b["language"], 3, lambda s, prev: prev.pose)
    with torch.no_grad():
        results = policy.run_stages(*args)
    center, ws_half = torch.tensor(policy.workspace.center), policy.workspace.half_size
    for result, inputs in zip(results, seen):
        m = result.render.mask[:, :, None]
        world = result.render.xyz  # (B, V, 3, H, W)
        if frame == "world" or result.stage == 0:
            expected = (world - center[:, None, None]) / ws_half
        else:
            T = torch.linalg.inv(result.T_world_rig)
            flat = world.permute(0, 1, 3, 4, 2).flatten(1, 3)  # (B, V*H*W, 3)
            expected = transform_points(T, flat).unflatten(1, world.permute(0, 1, 3, 4, 2).shape[1:4])
            expected = expected.permute(0, 1, 4, 2, 3) / result.half_size
        assert m.any()
        torch.testing.assert_close(inputs[:, :, 4:7] * m, expected * m, atol=1e-5, rtol=0)


def _assert_action_is_the_last_stage_decoded(policy, pred):
    """Decode the last stage's heatmaps and logits again, by brute force and in numpy (not the
    policy's lookup tables and torch decoding), and check the action is that decision: the
    best-scoring candidate point, the rotation of its classes (argmax at stage 0, the circular
    mean relative to the previous stage's pose after), the open / collision argmax."""
    from scipy.spatial.transform import Rotation

    last, cfg = pred.stages[-1], policy.config
    assert cfg.action.translation_decoding == "argmax" and cfg.action.refinement_rotation_decoding == "mean"
    r = policy.candidate_resolution()
    g = (2 * np.arange(r) + 1) / r - 1
    unit = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    T = last.T_world_rig[0].double().numpy()
    world = unit * last.half_size @ T[:3, :3].T + T[:3, 3]
    uv, depth = last.cameras.project(torch.from_numpy(world)[None])
    uv, depth = uv[0].numpy(), depth[0].numpy()  # (V, N, 2), (V, N)
    near, far = last.cameras.near[0].double().numpy()[:, None], last.cameras.far[0].double().numpy()[:, None]
    seen = (depth >= near - 1e-6) & (depth <= far + 1e-6)
    S = last.heatmap.shape[-1]
    probs = torch.softmax(last.heatmap[0].double().flatten(1), -1).numpy() * S * S  # (V, S*S)
    px = np.clip(np.rint(uv), 0, S - 1).astype(int)
    per_view = np.take_along_axis(probs, px[..., 1] * S + px[..., 0], 1)  # (V, N)
    scores = (per_view * seen).sum(0) / np.maximum(seen.sum(0), 1)
    nearest = np.linalg.norm(world - pred.action.position, axis=-1).argmin()
    assert np.linalg.norm(world[nearest] - pred.action.position) < 1e-5  # a candidate point...
    assert scores[nearest] >= scores.max() * (1 - 1e-6)  # ...and the best one

    logits = last.logits["rotation"][0].double().numpy()  # (3, 72)
    centres = np.deg2rad(np.arange(logits.shape[-1]) * cfg.action.rotation_resolution_deg - 180.0)
    if last.stage == 0:
        angles, reference = centres[logits.argmax(-1)], Rotation.identity()
    else:
        p = np.exp(logits - logits.max(-1, keepdims=True))
        p /= p.sum(-1, keepdims=True)
        angles = np.arctan2((p * np.sin(centres)).sum(-1), (p * np.cos(centres)).sum(-1))
        reference = Rotation.from_quat(pred.stage_poses[-2][3:])
    expected = reference * Rotation.from_euler("xyz", angles)
    assert (expected.inv() * Rotation.from_quat(pred.action.quaternion)).magnitude() < 1e-4
    for key, decided in (("open", pred.action.gripper_open), ("collision", pred.action.collision_avoidance)):
        assert decided == bool(last.logits[key][0].argmax() == 1)


def test_inference_stages_switch(tiny_config, episode_dir):
    from vihe.data.rlbench import RLBenchEpisode

    obs = RLBenchEpisode(episode_dir).observation(0, cameras=tuple(tiny_config.data.cameras))
    for n in (1, 2, 3):
        policy = VIHEPolicy(apply_overrides(tiny_config, [f"inference_stages={n}"]))
        pred = policy.predict(obs, "open the top drawer")
        assert len(pred.stage_poses) == n and len(pred.heatmaps) == n and len(pred.views) == n
        _assert_action_is_the_last_stage_decoded(policy, pred)
        assert pred.views[0].shape == (5, 7, 32, 32) and pred.heatmaps[0].shape == (5, 32, 32)
        # each view's heatmap is the softmax over that view's pixels of the raw logits (numpy reference)
        logits = pred.stages[-1].heatmap[0].detach().double().numpy().reshape(5, -1)
        expected = np.exp(logits - logits.max(-1, keepdims=True))
        expected /= expected.sum(-1, keepdims=True)
        np.testing.assert_allclose(pred.heatmaps[-1].reshape(5, -1), expected, atol=1e-6)
        assert np.isclose(np.linalg.norm(pred.action.quaternion), 1.0)


def test_save_and_load_round_trip(tiny_config, tmp_path, episode_dir):
    from vihe.data.rlbench import RLBenchEpisode

    policy = VIHEPolicy(tiny_config).eval()
    policy.save_pretrained(tmp_path / "ckpt")
    assert {p.name for p in (tmp_path / "ckpt").iterdir()} == {"model.safetensors", "config.json"}
    loaded = VIHEPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config == tiny_config
    obs = RLBenchEpisode(episode_dir).observation(0, cameras=tuple(tiny_config.data.cameras))
    a, b = policy.predict(obs, "open the top drawer"), loaded.predict(obs, "open the top drawer")
    np.testing.assert_allclose(a.action.pose, b.action.pose)
    np.testing.assert_allclose(a.heatmaps[2], b.heatmaps[2], atol=1e-6)
    with pytest.raises(VIHEError, match="no checkpoint here"):
        VIHEPolicy.from_pretrained(tmp_path)
    with pytest.raises(VIHEError, match="no such run"):
        VIHEPolicy.from_pretrained(tmp_path / "missing")
    other = apply_overrides(tiny_config, ["network.depth=3"])
    VIHEPolicy(other).save_pretrained(tmp_path / "deeper")
    (tmp_path / "deeper" / "config.json").write_text((tmp_path / "ckpt" / "config.json").read_text())
    with pytest.raises(VIHEError, match="do not match the config"):
        VIHEPolicy.from_pretrained(tmp_path / "deeper")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(tiny_config):
    cfg = apply_overrides(tiny_config, ["augmentation.in_hand=false"])
    torch.manual_seed(0)
    cpu = VIHEPolicy(cfg).eval()
    gpu = VIHEPolicy(cfg).eval()
    gpu.load_state_dict(cpu.state_dict())
    gpu.cuda()
    batch = _fake_batch(cfg)
    loss_cpu, _ = cpu(batch)
    loss_gpu, _ = gpu({k: v.cuda() if torch.is_tensor(v) else v for k, v in batch.items()})
    torch.testing.assert_close(loss_gpu.cpu(), loss_cpu, atol=1e-3, rtol=1e-3)
    a = cpu.act(batch["points"], batch["colors"], batch["valid"], batch["proprio"], batch["language"])
    b = gpu.act(*(batch[k].cuda() for k in ("points", "colors", "valid", "proprio", "language")))
    torch.testing.assert_close(b[0].heatmap.cpu(), a[0].heatmap, atol=1e-3, rtol=1e-3)


def test_malformed_batches_are_named(tiny_config):
    from vihe.errors import ShapeError

    policy = VIHEPolicy(tiny_config)
    batch = _fake_batch(tiny_config)
    with pytest.raises(ShapeError, match="batch pose: expected"):
        policy({**batch, "pose": batch["pose"][:, :3]})
    with pytest.raises(ShapeError, match="missing 'proprio'"):
        policy({k: v for k, v in batch.items() if k != "proprio"})


@pytest.mark.parametrize("frame", ["gripper", "world"])
def test_in_hand_rotation_perturbation_turns_about_the_chosen_axes(tiny_config, frame):
    from vihe.geometry.se3 import quat_to_matrix

    policy = VIHEPolicy(apply_overrides(tiny_config, [f"augmentation.in_hand_rotation_frame={frame}"]))
    gt = _random_poses(64, 5, tiny_config.workspace)
    pose = policy.in_hand_rig_pose(gt, torch.Generator().manual_seed(0))(1, None)
    R_rig, R_gt = quat_to_matrix(pose[:, 3:]), quat_to_matrix(gt[:, 3:])
    # "gripper": R_rig = R_gt D (D about the gripper's z, the fingers); "world": R_rig = D R_gt.
    delta = R_gt.transpose(-1, -2) @ R_rig if frame == "gripper" else R_rig @ R_gt.transpose(-1, -2)
    torch.testing.assert_close(delta[:, :, 2], torch.tensor([0, 0, 1.0]).expand(64, 3), atol=1e-5, rtol=0)
    yaw = torch.rad2deg(torch.atan2(delta[:, 1, 0], delta[:, 0, 0]))
    assert yaw.abs().max() <= 45 + 1e-3 and yaw.abs().max() > 30


def test_in_hand_rotation_offsets_are_most_likely_none_by_default(tiny_config):
    """``normal`` (default): std a third of the limit, clipped; ``uniform``: flat over the range."""
    from vihe.data.augment import random_rotation

    for distribution, (lo, hi) in (("normal", (0.11, 0.16)), ("uniform", (0.04, 0.07))):
        R = random_rotation(20000, (0.0, 0.0, 45.0), torch.Generator().manual_seed(0), "cpu", distribution)
        yaw = torch.rad2deg(torch.atan2(R[:, 1, 0], R[:, 0, 0]))
        assert yaw.abs().max() <= 45 + 1e-3
        near_zero = (yaw.abs() <= 2.5).float().mean()  # the identity's 5-degree bin
        assert lo <= near_zero <= hi, (distribution, float(near_zero))


@pytest.mark.parametrize("placement", ["inside_out", "outside_in"])
def test_local_mean_decoding_finds_the_target_between_the_candidates(tiny_config, placement):
    """Heatmaps peaked at the target's exact sub-pixel projections decode, with
    ``translation_decoding=local_mean``, to within a fraction of a grid cell of the target at
    every stage; the argmax is only as close as the nearest candidate."""
    cfg = apply_overrides(tiny_config, [f"rig.in_hand_placement={placement}"])
    fine = VIHEPolicy(apply_overrides(cfg, ["action.translation_decoding=local_mean"]))
    coarse = VIHEPolicy(cfg)
    gt = _random_poses(16, 7, cfg.workspace)
    for stage, result, _targets in _stages_at_their_targets(coarse, gt, seed=5):
        cell = 2 * result.half_size / coarse.candidate_resolution()
        err_fine = (fine.stage_pose(result)[:, :3] - gt[:, :3]).norm(dim=-1)
        err_coarse = (coarse.stage_pose(result)[:, :3] - gt[:, :3]).norm(dim=-1)
        assert err_fine.max() < 0.3 * cell, (stage, float(err_fine.max() / cell))
        assert err_fine.mean() < 0.5 * err_coarse.mean(), (stage, float(err_fine.mean()), float(err_coarse.mean()))


def test_a_narrow_refinement_span_decodes_its_targets_within_its_finer_classes(tiny_config):
    """With ``refinement_rotation_span_deg=[100, 100]`` the 72 classes of stages 1-2 are 1.39
    degrees apart: one-hot logits at their targets decode to the ground truth within one fine class,
    where stage 0's 5-degree classes leave up to ~4.5 degrees."""
    cfg = apply_overrides(tiny_config, ["action.refinement_rotation_span_deg=[100,100]"])
    policy = VIHEPolicy(cfg)
    gt = _random_poses(16, 4, cfg.workspace)
    width = 100.0 / 72
    for stage, result, targets in _stages_at_their_targets(policy, gt, seed=2, sharpness=30.0):
        assert (targets["rotation"] > 0).all() and (targets["rotation"] < 71).all(), "inside the span"
        error = torch.rad2deg(quat_angle(policy.stage_pose(result)[:, 3:], gt[:, 3:]))
        bound = 5.0 if stage == 0 else width  # the half-diagonal of a class, with slack for the Euler composition
        assert error.max() <= bound, (stage, float(error.max()), bound)


@pytest.mark.parametrize("in_hand_frame", ["approach", "gripper"])
def test_relative_rotation_targets_are_the_inverse_of_the_rig_offset(tiny_config, in_hand_frame):
    """A rig placed at the ground truth composed with a known local rotation D (rig = gt D) has
    rotation targets equal to the classes of D^T, whichever way the rig frame is turned, and its
    reference rotation is the rig pose's own rotation."""
    from vihe.geometry.se3 import euler_to_matrix, make_transform, matrix_to_bins, matrix_to_pose, pose_to_matrix

    cfg = apply_overrides(tiny_config, [f"rig.in_hand_frame={in_hand_frame}"])
    policy = VIHEPolicy(cfg)
    B = 8
    gt = _random_poses(B, 11, cfg.workspace)
    g = torch.Generator().manual_seed(3)
    D = euler_to_matrix(torch.deg2rad((torch.rand(B, 3, generator=g) * 2 - 1) * torch.tensor([20.0, 20.0, 60.0])))
    rig_pose = matrix_to_pose(make_transform(pose_to_matrix(gt)[:, :3, :3] @ D, gt[:, :3]))
    for stage in (1, 2):
        T, half = policy.rig_frame(stage, rig_pose, B)
        R_ref = policy.reference_rotation(stage, rig_pose, B)
        torch.testing.assert_close(R_ref, pose_to_matrix(rig_pose)[:, :3, :3])
        cams = stage_rig(policy.workspace, cfg.rig, stage, rig_pose, B)
        torch.testing.assert_close(cams.T_world_cam[:, 0, :3, 3], rig_pose[:, :3], atol=1e-6, rtol=0)  # inside-out
        result = StageResult(stage, cams, None, T, half, R_ref, None, {})
        targets = policy.stage_targets(result, gt)
        torch.testing.assert_close(targets["rotation"], matrix_to_bins(D.transpose(-1, -2)))


def test_in_hand_top_view_looks_along_the_fingers(tiny_config):
    """With the default ``approach`` frame the in-hand top camera looks along the gripper's z (the
    approach direction); the ``gripper`` frame's looks back along -z, at the wrist."""
    from vihe.geometry.se3 import quat_to_matrix

    gt = _random_poses(4, 2, tiny_config.workspace)
    z = quat_to_matrix(gt[:, 3:])[:, :, 2]
    for frame, sign in (("approach", 1.0), ("gripper", -1.0)):
        cams = stage_rig(
            VIHEPolicy(tiny_config).workspace,
            apply_overrides(tiny_config, [f"rig.in_hand_frame={frame}"]).rig,
            1,
            gt,
            4,
        )
        look = cams.T_world_cam[:, 0, :3, 2]  # camera z = viewing direction of the "top" view
        torch.testing.assert_close(look, sign * z, atol=1e-6, rtol=0)


def test_geometry_and_targets_stay_float32_under_bf16_autocast(tiny_config):
    """The training step runs under a bf16 autocast, but rig placement, cameras and targets must
    not: a bf16 world coordinate is only good to ~4 mm."""
    policy = VIHEPolicy(tiny_config).eval()
    batch = _fake_batch(tiny_config, B=2, seed=4)

    def run():
        results = policy.run_stages(
            batch["points"],
            batch["colors"],
            batch["valid"],
            batch["proprio"],
            batch["language"],
            3,
            policy.in_hand_rig_pose(batch["pose"], torch.Generator().manual_seed(2)),
            predict=False,
        )
        return results, [policy.stage_targets(r, batch["pose"]) for r in results]

    with torch.no_grad():
        plain, plain_targets = run()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mixed, mixed_targets = run()
    for a, b, ta, tb in zip(plain, mixed, plain_targets, mixed_targets):
        assert b.T_world_rig.dtype == torch.float32 and b.R_reference.dtype == torch.float32
        torch.testing.assert_close(b.T_world_rig, a.T_world_rig)
        torch.testing.assert_close(b.cameras.T_world_cam, a.cameras.T_world_cam)
        assert torch.equal(tb["rotation"], ta["rotation"])
        torch.testing.assert_close(tb["heatmap"], ta["heatmap"])


@pytest.mark.parametrize("name", ["paper", "cpu-small", "rvt", "rvt-small"])
def test_every_preset_builds_the_model_it_describes(name):
    """Each preset builds, round-trips through JSON, and has the stages and position
    information its name promises (RVT: one stage, learned positions instead of RoPE)."""
    from vihe.config import to_dict
    from vihe.policies.vihe.configuration import PRESETS, from_dict, load_config

    config = load_config(name)
    assert config.name == name and from_dict(type(config), to_dict(config)) == config
    policy = VIHEPolicy(config)
    rvt = name.startswith("rvt")
    assert config.num_stages == (1 if rvt else 3) and len(policy.heads) == config.num_stages
    assert (policy.network.patch_pos is not None) == rvt and config.network.rotary == (not rvt)
    assert config.rig.image_size % config.network.patch_size == 0
    assert set(PRESETS) == {"paper", "cpu-small", "rvt", "rvt-small"}


@pytest.mark.parametrize("decoding", ["mean", "argmax"])
def test_relative_stages_decode_rotation_by_the_chosen_rule(tiny_config, decoding):
    """A relative stage whose classes spread evenly about "no correction" keeps its reference
    rotation with the mean; the argmax picks one of the two tied neighbours. Stage 0 always takes
    the argmax."""
    from vihe.geometry.se3 import bins_to_euler

    cfg = apply_overrides(tiny_config, [f"action.refinement_rotation_decoding={decoding}"])
    policy = VIHEPolicy(cfg)
    B, n = 2, 72
    rig_pose = _random_poses(B, 5, cfg.workspace)
    R_ref = policy.reference_rotation(1, rig_pose, B)
    logits = torch.full((B, 3, n), -20.0)
    logits[:, :, 36] = 0.0  # identity ...
    logits[:, 2, [35, 37]] = 1.0  # ... but the yaw mass sits evenly on its two neighbours
    result = StageResult(1, None, None, None, None, R_ref, None, {"rotation": logits})
    euler = policy.stage_rotation(result)
    if decoding == "mean":
        torch.testing.assert_close(euler, torch.zeros(B, 3), atol=1e-6, rtol=0)
    else:
        torch.testing.assert_close(euler, bins_to_euler(logits.argmax(-1)))
        assert euler[:, 2].abs().min() > 0.08  # one 5-degree bin off
    stage0 = StageResult(0, None, None, None, None, torch.eye(3).expand(B, 3, 3), None, {"rotation": logits})
    torch.testing.assert_close(policy.stage_rotation(stage0), bins_to_euler(logits.argmax(-1)))
