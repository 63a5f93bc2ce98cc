"""The in-hand refinement switches: a continuous 6D residual rotation for the relative stages
(``action.refinement_rotation_head=continuous``) and in-hand rigs at the policy's own predictions
in training (``augmentation.in_hand_own_prediction``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from vihe.config import apply_overrides
from vihe.errors import ConfigError
from vihe.geometry.se3 import (
    euler_to_matrix,
    geodesic_angle,
    make_transform,
    matrix_to_pose,
    pose_to_matrix,
    rotation_6d_to_matrix,
)
from vihe.policies.vihe.configuration import migrate_saved_config
from vihe.policies.vihe.losses import stage_losses, stage_targets
from vihe.policies.vihe.policy import StageResult, VIHEPolicy
from vihe.rendering.rigs import stage_rig

from .test_policy import _fake_batch, _random_poses

CONTINUOUS = ["action.refinement_rotation_head=continuous"]


def _rz(deg: float) -> torch.Tensor:
    return torch.from_numpy(Rotation.from_euler("z", deg, degrees=True).as_matrix()).float()


def _as_6d(R: torch.Tensor) -> torch.Tensor:
    """The 6D form of rotation matrices ``(..., 3, 3)``: their first two columns."""
    return torch.cat((R[..., :, 0], R[..., :, 1]), -1)


# ------------------------------------------------------------------------------ 6D rotations
def test_6d_rotation_is_orthonormal_and_hand_checked_values_come_out():
    x = torch.randn(200, 6, generator=torch.Generator().manual_seed(0)) * 3
    R = rotation_6d_to_matrix(x)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3).expand(200, 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(200), atol=1e-5, rtol=0)
    torch.testing.assert_close(R[..., 0], torch.nn.functional.normalize(x[:, :3], dim=-1))  # a1's direction kept
    torch.testing.assert_close(rotation_6d_to_matrix(torch.tensor([1.0, 0, 0, 0, 1, 0])), torch.eye(3))
    # Gram-Schmidt: scale and the component of a2 along a1 do not matter
    torch.testing.assert_close(rotation_6d_to_matrix(torch.tensor([2.0, 0, 0, 1, 3, 0])), torch.eye(3))
    # the vectors are columns: x -> y, y -> -x is +90 degrees about z (rows would give -90)
    torch.testing.assert_close(rotation_6d_to_matrix(torch.tensor([0.0, 1, 0, -1, 0, 0])), _rz(90), atol=1e-6, rtol=0)


def test_geodesic_angle_against_hand_computed_angles_with_a_finite_gradient_at_zero():
    eye = torch.eye(3)
    assert geodesic_angle(eye, eye).item() == 0.0
    assert geodesic_angle(eye, _rz(90)).item() == pytest.approx(math.pi / 2, abs=1e-6)
    assert geodesic_angle(_rz(90), eye).item() == pytest.approx(math.pi / 2, abs=1e-6)
    assert geodesic_angle(_rz(30), _rz(-50)).item() == pytest.approx(math.radians(80), abs=1e-6)
    assert geodesic_angle(eye, _rz(179)).item() == pytest.approx(math.radians(179), abs=1e-5)
    # small angles keep their digits in float32 (acos(1 - 5e-9) is 0 there)
    assert geodesic_angle(eye, _rz(math.degrees(1e-4))).item() == pytest.approx(1e-4, rel=1e-3)
    rot = Rotation.random(50, random_state=1)
    other = Rotation.random(50, random_state=2)
    expected = (rot.inv() * other).magnitude()
    got = geodesic_angle(torch.from_numpy(rot.as_matrix()), torch.from_numpy(other.as_matrix()))
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-9)
    # the loss's gradient at "no error" is finite (acos's slope there is infinite)
    x = torch.tensor([1.0, 0, 0, 0, 1, 0], requires_grad=True)
    geodesic_angle(rotation_6d_to_matrix(x), eye).backward()
    assert torch.isfinite(x.grad).all()
    # and away from it the loss pulls the prediction towards the target
    x = _as_6d(_rz(20)).requires_grad_(True)
    angle = geodesic_angle(rotation_6d_to_matrix(x), eye)
    angle.backward()
    with torch.no_grad():
        assert geodesic_angle(rotation_6d_to_matrix(x - 0.01 * x.grad), eye) < angle


# ------------------------------------------------------------------------ continuous head
def test_continuous_head_adds_parameters_only_at_relative_stages_and_starts_at_no_correction(tiny_config):
    plain = VIHEPolicy(tiny_config)
    policy = VIHEPolicy(apply_overrides(tiny_config, CONTINUOUS)).eval()
    extra = set(policy.state_dict()) - set(plain.state_dict())
    assert set(plain.state_dict()) <= set(policy.state_dict())
    assert extra == {f"heads.{s}.residual_rotation.{p}" for s in (1, 2) for p in ("weight", "bias")}
    b = _fake_batch(policy.config, B=2, seed=3)
    args = (b["points"], b["colors"], b["valid"], b["proprio"], b["language"], 3, lambda s, prev: prev.pose)
    with torch.no_grad():
        results = policy.run_stages(*args)
    assert "rotation_6d" not in results[0].logits
    for result in results[1:]:
        assert set(result.logits) == {"rotation", "open", "collision", "rotation_6d"}
        assert result.logits["rotation_6d"].shape == (2, 6)
        torch.testing.assert_close(rotation_6d_to_matrix(result.logits["rotation_6d"]), torch.eye(3).expand(2, 3, 3))
        # "no correction": the stage keeps the previous stage's rotation
        torch.testing.assert_close(result.pose[:, 3:], results[result.stage - 1].pose[:, 3:], atol=1e-6, rtol=0)


def test_continuous_decoding_turns_the_reference_by_the_heads_6d_output(tiny_config):
    """Set the residual layers by hand: stage 1 outputs a fixed 30 degrees about z (bias only),
    stage 2 an input-dependent rotation. Each relative stage's pose is ``R_reference @ residual``
    (scipy reference); stage 0 still decodes its classes."""
    policy = VIHEPolicy(apply_overrides(tiny_config, CONTINUOUS)).eval()
    with torch.no_grad():
        policy.heads[1].residual_rotation.bias.copy_(_as_6d(_rz(30)))
        torch.nn.init.normal_(
            policy.heads[2].residual_rotation.weight, std=0.5, generator=torch.Generator().manual_seed(0)
        )
    b = _fake_batch(policy.config, B=2, seed=5)
    args = (b["points"], b["colors"], b["valid"], b["proprio"], b["language"], 3, lambda s, prev: prev.pose)
    with torch.no_grad():
        results = policy.run_stages(*args)
    classes = euler_to_matrix(policy.stage_rotation(results[0]))
    torch.testing.assert_close(pose_to_matrix(results[0].pose)[:, :3, :3], classes, atol=1e-5, rtol=0)
    for result in results[1:]:
        previous = Rotation.from_quat(results[result.stage - 1].pose[:, 3:].numpy())
        torch.testing.assert_close(
            result.R_reference, torch.from_numpy(previous.as_matrix()).float(), atol=1e-5, rtol=0
        )
        x = result.logits["rotation_6d"].double().numpy()
        if result.stage == 1:
            residual = Rotation.from_euler("z", [[30], [30]], degrees=True)
        else:
            assert np.abs(x[0] - x[1]).max() > 1e-3, "stage 2's residual must depend on its input"
            a1 = x[:, :3] / np.linalg.norm(x[:, :3], axis=-1, keepdims=True)
            a2 = x[:, 3:] - (a1 * x[:, 3:]).sum(-1, keepdims=True) * a1
            a2 /= np.linalg.norm(a2, axis=-1, keepdims=True)
            residual = Rotation.from_matrix(np.stack((a1, a2, np.cross(a1, a2)), -1))
        expected = previous * residual
        decoded = Rotation.from_quat(result.pose[:, 3:].numpy())
        assert (expected.inv() * decoded).magnitude().max() < 1e-4
        # the classes no longer decide: their own answer is another rotation
        by_classes = previous * Rotation.from_matrix(euler_to_matrix(policy.stage_rotation(result)).double().numpy())
        assert (by_classes.inv() * decoded).magnitude().min() > 1e-3


def _stage_one_result(policy, gt, offset_deg):
    """A stage-1 ``StageResult`` with its rig at the ground truth turned by ``offset_deg`` about
    the gripper's z axis (logits filled in by the caller)."""
    R = pose_to_matrix(gt)[:, :3, :3] @ _rz(offset_deg)
    rig_pose = matrix_to_pose(make_transform(R, gt[:, :3]))
    B, cfg = gt.shape[0], policy.config
    T, half = policy.rig_frame(1, rig_pose, B)
    cams = stage_rig(policy.workspace, cfg.rig, 1, rig_pose, B)
    S = cfg.rig.image_size
    return StageResult(1, cams, None, T, half, policy.reference_rotation(1, rig_pose, B), torch.zeros(B, 5, S, S), {})


def test_residual_loss_is_the_weighted_angle_to_the_true_correction(tiny_config):
    cfg = apply_overrides(tiny_config, CONTINUOUS + ["action.continuous_rotation_loss_weight=2.0"])
    policy = VIHEPolicy(cfg)
    gt = _random_poses(3, 7, cfg.workspace)
    result = _stage_one_result(policy, gt, 40.0)  # the true correction is -40 degrees about z
    torch.testing.assert_close(
        stage_targets(cfg, result, gt)["relative_rotation"], _rz(-40).expand(3, 3, 3), atol=1e-5, rtol=0
    )
    zeros = {"rotation": torch.zeros(3, 3, 72), "open": torch.zeros(3, 2), "collision": torch.zeros(3, 2)}
    open_, collision = torch.zeros(3), torch.zeros(3)
    for predicted_deg, error_deg in ((0, 40), (-40, 0), (40, 80), (-10, 30)):
        result.logits = {**zeros, "rotation_6d": _as_6d(_rz(predicted_deg)).expand(3, 6)}
        losses = stage_losses(cfg, result, gt, open_, collision)
        torch.testing.assert_close(
            losses["rotation_residual"], torch.full((3,), 2.0 * math.radians(error_deg)), atol=2e-5, rtol=0
        )
        # the class loss stays: 3 axes of uniform logits over 72 classes
        torch.testing.assert_close(losses["rotation"], torch.full((3,), 3 * math.log(72)))
    plain = tiny_config
    assert "rotation_residual" not in stage_losses(plain, result, gt, open_, collision)


# ------------------------------------------------------------------ rigs at own predictions
def _captured_placements(policy, batch, seed):
    """Run the stages as training does with rigs placed by the policy's training placement:
    ``(results, {stage: placed pose})``."""
    place = policy.in_hand_rig_pose(batch["pose"], torch.Generator().manual_seed(seed))
    placed = {}

    def capture(stage, previous):
        placed[stage] = place(stage, previous)
        return placed[stage]

    b = batch
    with torch.no_grad():
        results = policy.run_stages(
            b["points"], b["colors"], b["valid"], b["proprio"], b["language"], 3, capture,
            target_position=b["pose"][:, :3],
        )  # fmt: skip
    return results, placed


def test_own_prediction_places_the_rig_at_the_previous_decoded_pose_or_the_perturbed_ground_truth(tiny_config):
    B = 8
    batch = _fake_batch(tiny_config, B=B, seed=2)
    batch["open"], batch["collision"] = torch.zeros(B), torch.zeros(B)
    perturbed = VIHEPolicy(tiny_config).eval()
    own = VIHEPolicy(apply_overrides(tiny_config, ["augmentation.in_hand_own_prediction=1"])).eval()
    own.load_state_dict(perturbed.state_dict())
    results, placed = _captured_placements(own, batch, seed=0)
    for stage in (1, 2):
        assert torch.equal(placed[stage], results[stage - 1].pose)
        torch.testing.assert_close(results[stage].T_world_rig[:, :3, 3], results[stage - 1].pose[:, :3])
    _, at_gt = _captured_placements(perturbed, batch, seed=0)
    reference = perturbed.in_hand_rig_pose(batch["pose"], torch.Generator().manual_seed(0))
    for stage in (1, 2):
        assert torch.equal(at_gt[stage], reference(stage, None))
        assert (at_gt[stage] - placed[stage]).abs().max() > 1e-3

    half = VIHEPolicy(apply_overrides(tiny_config, ["augmentation.in_hand_own_prediction=0.5"])).eval()
    half.load_state_dict(perturbed.state_dict())
    torch.manual_seed(123)  # the draws must not come from the global generator
    first_results, first = _captured_placements(half, batch, seed=4)
    torch.manual_seed(456)
    _, again = _captured_placements(half, batch, seed=4)
    _, other = _captured_placements(half, batch, seed=5)
    taken_by_seed = []
    for stage in (1, 2):
        assert torch.equal(first[stage], again[stage])
        taken = (first[stage] == first_results[stage - 1].pose).all(-1)
        # the others are the perturbed ground truth: within the perturbation's bounds
        limit = tiny_config.augmentation.in_hand_translation[stage - 1]
        assert ((first[stage][~taken, :3] - batch["pose"][~taken, :3]).abs() <= limit + 1e-6).all()
        taken_by_seed.append(taken)
    taken = torch.cat(taken_by_seed)
    assert 0 < int(taken.sum()) < taken.numel(), "p=0.5 must place some rigs at each"
    assert any(not torch.equal(first[s], other[s]) for s in (1, 2))


def test_a_target_outside_the_own_predictions_cube_still_gives_finite_losses(tiny_config):
    cfg = apply_overrides(tiny_config, ["augmentation.in_hand_own_prediction=1"])
    torch.manual_seed(0)
    policy = VIHEPolicy(cfg)
    B = 4
    batch = _fake_batch(cfg, B=B, seed=6)
    batch["open"], batch["collision"] = torch.zeros(B), torch.zeros(B)
    results, _ = _captured_placements(policy.eval(), batch, seed=1)
    unseen = 0
    for result in results[1:]:
        visible = stage_targets(cfg, result, batch["pose"])["visible"]
        losses = stage_losses(cfg, result, batch["pose"], batch["open"], batch["collision"])
        nowhere = ~visible.any(-1)
        unseen += int(nowhere.sum())
        assert all(torch.isfinite(v).all() for v in losses.values())
        assert (losses["translation"][nowhere] == 0).all()
    assert unseen > 0, "the untrained policy's predictions must leave some target outside its cube"


# ------------------------------------------------------------------------------ training
@pytest.mark.parametrize(
    "overrides",
    [
        CONTINUOUS,
        ["augmentation.in_hand_own_prediction=1"],
        ["augmentation.in_hand_own_prediction=0.5", *CONTINUOUS, "action.rotation_feature_weights=location"],
    ],
)
def test_the_tiny_policy_trains_a_step_with_each_switch(tiny_config, overrides):
    cfg = apply_overrides(tiny_config, overrides)
    torch.manual_seed(0)
    policy = VIHEPolicy(cfg).train()
    batch = _fake_batch(cfg, B=2, seed=8)
    optimizer = torch.optim.SGD(policy.parameters(), lr=0.1)
    loss, info = policy(batch, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(loss)
    continuous = cfg.action.refinement_rotation_head == "continuous"
    assert ("stage1/rotation_residual" in info) == continuous and "stage0/rotation_residual" not in info
    loss.backward()
    for name, p in policy.named_parameters():
        if p.requires_grad and p.grad is not None:
            assert torch.isfinite(p.grad).all(), name
    if continuous:
        for stage in (1, 2):
            head = policy.heads[stage].residual_rotation
            assert head.weight.grad.abs().sum() > 0 and head.bias.grad.abs().sum() > 0
    optimizer.step()
    again, _ = policy(batch, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(again) and again.item() != loss.item()


# -------------------------------------------------------------------------------- config
def test_switch_config_validation_and_saved_configs_without_them(tiny_config):
    for bad, key in (
        ("action.refinement_rotation_head=residual", "refinement_rotation_head"),
        ("action.continuous_rotation_loss_weight=0", "continuous_rotation_loss_weight"),
        ("action.continuous_rotation_loss_weight=-1", "continuous_rotation_loss_weight"),
        ("action.continuous_rotation_loss_weight=inf", "continuous_rotation_loss_weight"),
        ("augmentation.in_hand_own_prediction=-0.1", "in_hand_own_prediction"),
        ("augmentation.in_hand_own_prediction=1.5", "in_hand_own_prediction"),
    ):
        with pytest.raises(ConfigError, match=key):
            apply_overrides(tiny_config, [bad])
    with pytest.raises(ConfigError, match="refinement_rotation_head.*relative_refinement"):
        apply_overrides(tiny_config, [*CONTINUOUS, "action.relative_refinement=false"])
    ok = apply_overrides(tiny_config, [*CONTINUOUS, "augmentation.in_hand_own_prediction=0.25"])
    assert ok.continuous_rotation(1) and ok.continuous_rotation(2) and not ok.continuous_rotation(0)
    assert not tiny_config.continuous_rotation(1)
    from vihe.config import from_dict, to_dict
    from vihe.policies.vihe.configuration import VIHEConfig

    saved = to_dict(tiny_config)
    del saved["action"]["refinement_rotation_head"], saved["action"]["continuous_rotation_loss_weight"]
    del saved["augmentation"]["in_hand_own_prediction"]
    loaded = from_dict(VIHEConfig, migrate_saved_config(saved))
    assert loaded == tiny_config


def test_resume_with_both_switches_continues_to_the_same_result(tiny_run_config, episode_dir, sample_cache, tmp_path):
    """The own-prediction draws come from the step's generator: an interrupted and resumed run
    ends with the same weights as a straight one."""
    from safetensors.torch import load_file

    from vihe.checkpoint import resolve_checkpoint
    from vihe.training.loop import train

    cfg = tiny_run_config.override(
        ["training.save_every=0", "training.val_every=0", "augmentation.in_hand_own_prediction=0.5", *CONTINUOUS]
    )
    common = {"cache_dir": sample_cache, "progress": False}
    train(cfg, [episode_dir], tmp_path / "straight", 3, **common)
    assert train(cfg, [episode_dir], tmp_path / "resumed", 3, max_minutes=0.0, **common).steps == 1
    train(cfg, [episode_dir], tmp_path / "resumed", 3, resume=True, **common)
    a, b = (load_file(str(resolve_checkpoint(tmp_path / run) / "model.safetensors")) for run in ("straight", "resumed"))
    assert a.keys() == b.keys() and "heads.1.residual_rotation.weight" in a
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=0, rtol=0, msg=k)
