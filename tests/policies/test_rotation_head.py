"""The autoregressive rotation head (``action.rotation_head=autoregressive``): y follows the x class
and z the x and y classes, acting decodes the axes in order, training conditions on the
jittered ground-truth classes drawn from the step's generator; the default head is unchanged."""

from __future__ import annotations

import math

import pytest
import torch

from vihe.config import apply_overrides
from vihe.errors import ConfigError
from vihe.geometry.se3 import euler_to_quat
from vihe.policies.vihe.autoregressive import jittered_classes, shift_classes
from vihe.policies.vihe.configuration import ActionConfig
from vihe.policies.vihe.heads import ActionHead
from vihe.policies.vihe.policy import VIHEPolicy

from .test_policy import _fake_batch

AUTOREGRESSIVE = ["action.rotation_head=autoregressive"]
GELU_1 = 0.5 * (1 + math.erf(1 / math.sqrt(2)))  # GELU(1)


def _head_inputs(B=3, V=5, F=4, S=6, dim=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(B, V, S, S, generator=g),
        torch.randn(B, V, F, S, S, generator=g),
        torch.randn(B, dim, generator=g),
    )


def test_y_logits_change_with_the_x_condition_only_and_z_with_both():
    torch.manual_seed(0)
    head = ActionHead(5, 4, 8, hidden=16, n_bins=12, rotation_head="autoregressive")
    inputs = _head_inputs()

    def rotation(x, y):
        return head(*inputs, rotation_condition=torch.tensor([[x, y]] * 3))["rotation"]

    base, other_x, other_y = rotation(3, 5), rotation(4, 5), rotation(3, 6)
    assert base.shape == (3, 3, 12)
    # x never depends on the conditioning; y only on the x class; z on both
    torch.testing.assert_close(other_x[:, 0], base[:, 0], rtol=0, atol=0)
    torch.testing.assert_close(other_y[:, 0], base[:, 0], rtol=0, atol=0)
    torch.testing.assert_close(other_y[:, 1], base[:, 1], rtol=0, atol=0)
    assert (other_x[:, 1] - base[:, 1]).abs().min() > 0
    assert (other_x[:, 2] - base[:, 2]).abs().max() > 1e-4
    assert (other_y[:, 2] - base[:, 2]).abs().max() > 1e-4


def _hand_set_head(n_bins=4, hidden=8):
    """x logits ``[0, 3, 1, 2]`` whatever the input; y = GELU(1) at class ``(x + 1) % 4``; z =
    GELU(1) at ``(y + 1) % 4`` plus GELU(1) / 2 at ``x``."""
    head = ActionHead(5, 4, 8, hidden=hidden, n_bins=n_bins, rotation_head="autoregressive")
    last, chain = head.mlp[-1], head.conditioned_rotation
    roll = torch.roll(torch.eye(n_bins), 1, 0)  # roll[j, i] = 1 where j = (i + 1) % n
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.0, 3.0, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0]))
        for net in (chain.y, chain.z):
            for layer in (net[0], net[2]):
                layer.weight.zero_()
                layer.bias.zero_()
        chain.y[0].weight[:n_bins, hidden : hidden + n_bins] = torch.eye(n_bins)  # unit i: one_hot(x)[i]
        chain.y[2].weight[:, :n_bins] = roll
        chain.z[0].weight[:n_bins, hidden + n_bins :] = torch.eye(n_bins)  # units 0..3: one_hot(y)
        chain.z[0].weight[n_bins : 2 * n_bins, hidden : hidden + n_bins] = torch.eye(n_bins)  # 4..7: one_hot(x)
        chain.z[2].weight[:, :n_bins] = roll
        chain.z[2].weight[:, n_bins : 2 * n_bins] = 0.5 * torch.eye(n_bins)
    return head.eval()


def test_acting_decodes_x_then_conditions_y_on_its_argmax_and_z_on_both():
    head = _hand_set_head()
    g = GELU_1
    acted = head(*_head_inputs(B=2))["rotation"]
    # x = argmax [0, 3, 1, 2] = 1 -> y peaks at 2 -> z peaks at 3, with x's half weight at 1
    expected = torch.tensor([[0.0, 3.0, 1.0, 2.0], [0.0, 0.0, g, 0.0], [0.0, g / 2, 0.0, g]])
    torch.testing.assert_close(acted, expected.expand(2, 3, 4))
    assert acted.argmax(-1).tolist() == [[1, 2, 3]] * 2
    # training's conditioning replaces the argmax: x = 3, y = 0
    taught = head(*_head_inputs(B=2), rotation_condition=torch.tensor([[3, 0]] * 2))["rotation"]
    expected = torch.tensor([[0.0, 3.0, 1.0, 2.0], [g, 0.0, 0.0, 0.0], [0.0, g, 0.0, g / 2]])
    torch.testing.assert_close(taught, expected.expand(2, 3, 4))


def test_shifted_classes_wrap_round_the_circle_or_stop_at_the_edge():
    classes = torch.tensor([[0, 71], [5, 70]])
    shifts = torch.tensor([[-2, 2], [1, -1]])
    assert shift_classes(classes, shifts, 72, wrap=True).tolist() == [[70, 1], [6, 69]]
    assert shift_classes(classes, shifts, 72, wrap=False).tolist() == [[0, 71], [6, 69]]


def test_jitter_draws_every_shift_in_the_closed_range_uniformly_from_the_generator():
    n = 20000
    middle = torch.full((n, 2), 36)
    drawn = jittered_classes(middle, 2, 72, True, torch.Generator().manual_seed(0))
    counts = torch.bincount(drawn.flatten(), minlength=72)
    assert set(drawn.unique().tolist()) == {34, 35, 36, 37, 38}  # both ends included
    assert ((counts[34:39] / (2 * n) - 0.2).abs() < 0.02).all()
    again = jittered_classes(middle, 2, 72, True, torch.Generator().manual_seed(0))
    assert torch.equal(again, drawn)
    edge = torch.zeros(n, 1, dtype=torch.long)
    wrapped = jittered_classes(edge, 2, 72, True, torch.Generator().manual_seed(1))
    assert set(wrapped.unique().tolist()) == {70, 71, 0, 1, 2}
    held = jittered_classes(edge, 2, 72, False, torch.Generator().manual_seed(1))
    assert set(held.unique().tolist()) == {0, 1, 2}
    assert abs((held == 0).float().mean().item() - 0.6) < 0.02  # shifts -2, -1 and 0 stop at 0
    # no jitter: the classes themselves, and nothing drawn from the generator
    g = torch.Generator().manual_seed(2)
    state = g.get_state()
    assert torch.equal(jittered_classes(middle, 0, 72, True, g), middle)
    assert torch.equal(g.get_state(), state)


def test_training_conditions_on_the_stage_targets_jittered_by_the_stage_span(tiny_config):
    """At jitter 0 the classes the head receives in training are its stage's rotation targets
    (relative to the stage's reference); with jitter they are within ``jitter`` of them, round the
    circle at the 360-degree stage 0 and held at the edge of a 90-degree refinement span."""
    cfg = apply_overrides(tiny_config, [*AUTOREGRESSIVE, "action.rotation_conditioning_jitter=0"])
    policy = VIHEPolicy(cfg)
    b = _fake_batch(cfg, B=2, seed=3)
    seen = []
    for head in policy.heads:
        head.register_forward_pre_hook(lambda module, args: seen.append(args[4]))
    g = torch.Generator().manual_seed(0)
    args = (b["points"], b["colors"], b["valid"], b["proprio"], b["language"], 3, policy.in_hand_rig_pose(b["pose"], g))
    results = policy.run_stages(*args, predict=False, rotation_condition=policy.rotation_conditioning(b["pose"], g))
    assert len(seen) == 3
    for result, condition in zip(results, seen, strict=True):
        targets = policy.stage_targets(result, b["pose"])["rotation"]
        assert torch.equal(condition, targets[:, :2]), f"stage {result.stage}"
    assert not torch.equal(seen[0], seen[1])  # the stages' references differ: so do their classes

    cfg = apply_overrides(tiny_config, [*AUTOREGRESSIVE, "action.refinement_rotation_span_deg=[90,90]"])
    policy, B = VIHEPolicy(cfg), 4000
    # roll 180 degrees: class 0 of the full circle; roll 80 degrees: beyond the 90-degree span's edge
    pose = torch.cat((torch.zeros(B, 3), euler_to_quat(torch.tensor([[math.pi, 0.0, 0.0]])).float().expand(B, 4)), -1)
    condition = policy.rotation_conditioning(pose, torch.Generator().manual_seed(1))
    eye = torch.eye(3).expand(B, 3, 3)
    stage0 = condition(0, eye)
    assert set(stage0[:, 0].unique().tolist()) == {70, 71, 0, 1, 2}
    assert set(stage0[:, 1].unique().tolist()) == {34, 35, 36, 37, 38}
    pose = pose.clone()
    pose[:, 3:] = euler_to_quat(torch.tensor([[math.radians(80), 0.0, 0.0]])).float()
    stage1 = policy.rotation_conditioning(pose, torch.Generator().manual_seed(2))(1, eye)
    assert set(stage1[:, 0].unique().tolist()) == {69, 70, 71}
    assert set(stage1[:, 1].unique().tolist()) == {34, 35, 36, 37, 38}
    assert VIHEPolicy(tiny_config).rotation_conditioning(pose, None) is None


def test_acting_gives_the_training_logits_conditioned_on_its_own_argmax(tiny_config):
    """Stage by stage, the acting logits are the training path's with the acted argmax classes as
    the conditioning, so the decoded angles are the argmax of x, of y given it, of z given both."""
    cfg = apply_overrides(tiny_config, AUTOREGRESSIVE)
    torch.manual_seed(0)
    policy = VIHEPolicy(cfg).eval()
    b = _fake_batch(cfg, B=2, seed=4)
    args = (b["points"], b["colors"], b["valid"], b["proprio"], b["language"], 3, lambda s, prev: prev.pose)
    with torch.no_grad():
        acted = policy.run_stages(*args)
        own = policy.run_stages(*args, rotation_condition=lambda s, R: acted[s].logits["rotation"].argmax(-1)[:, :2])
        shifted = policy.run_stages(
            *args, rotation_condition=lambda s, R: (acted[s].logits["rotation"].argmax(-1)[:, :2] + 1) % 72
        )
    for a, o in zip(acted, own, strict=True):
        torch.testing.assert_close(o.logits["rotation"], a.logits["rotation"])
        torch.testing.assert_close(o.pose, a.pose)
    assert (shifted[0].logits["rotation"][:, 1] - acted[0].logits["rotation"][:, 1]).abs().max() > 1e-4


@pytest.mark.parametrize("stages", [1, 3])
def test_a_tiny_policy_trains_a_step_with_the_autoregressive_head(tiny_config, stages):
    """Every parameter, the y and z networks' included, gets a gradient and the step lowers the
    loss on its batch (the one-stage RVT baseline included)."""
    cfg = apply_overrides(tiny_config, [*AUTOREGRESSIVE, f"num_stages={stages}", f"inference_stages={stages}"])
    torch.manual_seed(0)
    policy = VIHEPolicy(cfg)
    assert policy.heads[0].mlp[-1].out_features == 72 + 4
    b = _fake_batch(cfg)
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    loss, _ = policy(b, generator=torch.Generator().manual_seed(0))
    loss.backward()
    missing = [n for n, p in policy.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing
    assert any("conditioned_rotation.z" in n for n, _ in policy.named_parameters())
    optimizer.step()
    after, _ = policy(b, generator=torch.Generator().manual_seed(0))
    assert after < loss


def test_the_jitter_comes_from_the_training_generator(tiny_config):
    """In-hand placement off, the jitter is the generator's only use: equal generators give
    bit-equal losses, other seeds other losses; without jitter the seed does not matter."""
    b = _fake_batch(tiny_config)
    calls = iter(range(100, 200))

    def loss(jitter, seed):
        cfg = apply_overrides(
            tiny_config,
            [*AUTOREGRESSIVE, f"action.rotation_conditioning_jitter={jitter}", "augmentation.in_hand=false"],
        )
        torch.manual_seed(0)
        policy = VIHEPolicy(cfg)
        torch.manual_seed(next(calls))  # the global generator is in another state at every call
        return policy(b, generator=torch.Generator().manual_seed(seed))[0].item()

    assert loss(2, 0) == loss(2, 0)
    assert loss(2, 0) != loss(2, 1)
    assert loss(0, 0) == loss(0, 1)


def test_the_independent_head_has_no_new_parameters(tiny_config):
    plain, chained = VIHEPolicy(tiny_config), VIHEPolicy(apply_overrides(tiny_config, AUTOREGRESSIVE))
    assert plain.config.action.rotation_head == "independent"
    assert all(head.conditioned_rotation is None for head in plain.heads)
    assert not any("conditioned_rotation" in k for k in plain.state_dict())
    assert plain.heads[0].mlp[-1].out_features == 3 * 72 + 4
    assert plain.rotation_conditioning(torch.zeros(2, 7), None) is None
    assert {k for k in chained.state_dict()} - {k for k in plain.state_dict()}


def test_rotation_head_settings_are_checked():
    with pytest.raises(ConfigError, match="action.rotation_conditioning_jitter"):
        ActionConfig(rotation_conditioning_jitter=-1)
    with pytest.raises(ConfigError, match="action.rotation_head"):
        ActionConfig(rotation_head="joint")
    from vihe.policies.vihe.configuration import load_config

    with pytest.raises(ConfigError, match="rotation_head"):
        load_config("cpu-small", ["action.rotation_head=joint"])
    with pytest.raises(ConfigError, match="rotation_conditioning_jitter"):
        load_config("cpu-small", ["action.rotation_conditioning_jitter=-2"])
    assert load_config("rvt", AUTOREGRESSIVE).action.rotation_head == "autoregressive"
