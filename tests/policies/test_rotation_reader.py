"""The layout-keeping rotation reader (``network.rotation_reader=conv``): a small CNN over every view's
decoder features, flattened, beside the pooled inputs of each stage's head; off, the head is unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vihe.config import apply_overrides
from vihe.errors import ConfigError
from vihe.policies.vihe.configuration import NetworkConfig, load_config
from vihe.policies.vihe.heads import ActionHead, LayoutReader
from vihe.policies.vihe.policy import VIHEPolicy

from .test_policy import _fake_batch

CONV = ["network.rotation_reader=conv"]


def _head_inputs(B=2, V=5, Fc=4, S=12, dim=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(B, V, S, S, generator=g),
        torch.randn(B, V, Fc, S, S, generator=g),
        torch.randn(B, dim, generator=g),
    )


def _reference_reading(reader: LayoutReader, features: torch.Tensor) -> torch.Tensor:
    """View by view with the functional convolutions, each view's map flattened (channel, row,
    column) and the views concatenated in order, then the linear layer and GELU."""
    convs = [m for m in reader.cnn if isinstance(m, torch.nn.Conv2d)]
    per_view = []
    for v in range(features.shape[1]):
        x = features[:, v]
        for conv in convs:
            x = F.gelu(F.conv2d(x, conv.weight, conv.bias, stride=conv.stride, padding=conv.padding))
        per_view.append(x.flatten(1))
    linear = reader.project[0]
    return F.gelu(torch.cat(per_view, 1) @ linear.weight.T + linear.bias)


# Hand-computed: 32 -> 16 -> 8 -> 4 and 44 -> 22 -> 11 -> 6 pixels a side, 64 channels, 5 views.
@pytest.mark.parametrize("S,flat", [(32, 5 * 64 * 4 * 4), (44, 5 * 64 * 6 * 6)])
def test_the_reader_reads_every_view_with_its_layout_for_any_image_size(S, flat):
    torch.manual_seed(0)
    reader = LayoutReader(5, 4, S, hidden=16)
    assert reader.project[0].in_features == flat
    _, features, _ = _head_inputs(B=3, S=S)
    out = reader(features)
    assert out.shape == (3, 16)
    torch.testing.assert_close(out, _reference_reading(reader, features), atol=1e-5, rtol=1e-5)
    # channels-last features (the decoder's layout) read the same
    channels_last = features.flatten(0, 1).contiguous(memory_format=torch.channels_last).view(features.shape)
    torch.testing.assert_close(reader(channels_last), out, atol=1e-5, rtol=1e-5)


def test_an_in_plane_turn_the_pooled_inputs_cannot_see_the_reader_can():
    """Every view's features turned by 90 degrees in the image plane: the same values per channel
    (max pool) and, under a uniform heatmap, the same weighted mean; the flattened layout differs."""
    torch.manual_seed(0)
    head = ActionHead(5, 4, 8, hidden=16, n_bins=12, rotation_reader="conv", image_size=12)
    _, features, pooled = _head_inputs()
    turned = torch.rot90(features, 1, dims=(-2, -1))
    uniform = torch.zeros(2, 5, 12, 12)
    torch.testing.assert_close(
        head.pooled_inputs(uniform, turned, pooled), head.pooled_inputs(uniform, features, pooled), atol=1e-6, rtol=0
    )
    assert (head.reader(turned) - head.reader(features)).abs().max() > 1e-3
    a, b = head(uniform, features, pooled), head(uniform, turned, pooled)
    assert (a["rotation"] - b["rotation"]).abs().max() > 1e-4


@pytest.mark.parametrize("input_norm", ["none", "running"])
def test_the_mlp_reads_the_pooled_inputs_then_the_reading_and_the_features_get_its_gradient(input_norm):
    torch.manual_seed(0)
    V, Fc, dim, hidden = 5, 4, 8, 16
    head = ActionHead(
        V, Fc, dim, hidden=hidden, n_bins=12, input_norm=input_norm, rotation_reader="conv", image_size=12
    )
    width = V * 2 * Fc + dim
    assert head.mlp[0].in_features == width + hidden
    heatmap, features, pooled = _head_inputs()
    head.eval()
    x = head.pooled_inputs(heatmap, features, pooled)
    if head.input_norm is not None:
        x = head.input_norm(x)
    expected = head.mlp(torch.cat((x, _reference_reading(head.reader, features)), -1))
    torch.testing.assert_close(head(heatmap, features, pooled)["rotation"].flatten(1), expected[:, :36])
    # With the pooled inputs' weights zeroed, the features' gradient can only come through the reader.
    with torch.no_grad():
        head.mlp[0].weight[:, :width] = 0
    features.requires_grad_(True)
    head(heatmap, features, pooled)["rotation"].sum().backward()
    assert features.grad is not None and features.grad.abs().sum() > 0


def test_the_reader_runs_under_bf16_autocast():
    torch.manual_seed(0)
    head = ActionHead(5, 4, 8, hidden=16, n_bins=12, rotation_reader="conv", image_size=12)
    heatmap, features, pooled = _head_inputs()
    with torch.no_grad():
        plain = head(heatmap, features, pooled)["rotation"]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mixed = head(heatmap, features.bfloat16(), pooled)["rotation"]
    assert mixed.dtype == torch.float32 and torch.isfinite(mixed).all()
    torch.testing.assert_close(mixed, plain, atol=0.05, rtol=0.05)


def test_the_pooled_reader_has_no_new_parameters(tiny_config):
    plain, conv = VIHEPolicy(tiny_config), VIHEPolicy(apply_overrides(tiny_config, CONV))
    assert plain.config.network.rotation_reader == "pooled"
    assert all(head.reader is None for head in plain.heads)
    assert not any("reader" in k for k in plain.state_dict())
    width = 5 * 2 * tiny_config.network.feature_channels + tiny_config.network.dim
    assert plain.heads[0].mlp[0].in_features == width
    added = set(conv.state_dict()) - set(plain.state_dict())
    assert added and all(".reader." in k for k in added)
    assert {k.split(".")[1] for k in added} == {str(s) for s in range(tiny_config.num_stages)}


@pytest.mark.parametrize("stages", [1, 3])
def test_a_tiny_policy_trains_a_step_and_acts_with_the_conv_reader(tiny_config, stages):
    """Every parameter, each stage's reader included, gets a finite gradient (the one-stage RVT
    baseline too); the policy then acts on a batch."""
    cfg = apply_overrides(tiny_config, [*CONV, f"num_stages={stages}", f"inference_stages={stages}"])
    torch.manual_seed(0)
    policy = VIHEPolicy(cfg)
    assert len(policy.heads) == stages and all(isinstance(h.reader, LayoutReader) for h in policy.heads)
    b = _fake_batch(cfg)
    loss, _ = policy(b, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(loss)
    loss.backward()
    missing = [n for n, p in policy.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing
    for head in policy.heads:
        assert all(p.grad.abs().sum() > 0 for p in head.reader.parameters())
    policy.eval()
    with torch.no_grad():
        acted = policy.act(b["points"], b["colors"], b["valid"], b["proprio"], b["language"])
    assert len(acted) == stages and acted[-1].pose.shape == (2, 7) and torch.isfinite(acted[-1].pose).all()


def test_a_tiny_policy_with_the_conv_reader_predicts_from_an_observation(tiny_config, episode_dir):
    from vihe.data.rlbench import RLBenchEpisode

    obs = RLBenchEpisode(episode_dir).observation(0, cameras=tuple(tiny_config.data.cameras))
    policy = VIHEPolicy(apply_overrides(tiny_config, CONV)).eval()
    pred = policy.predict(obs, "open the top drawer")
    assert len(pred.stage_poses) == tiny_config.inference_stages
    assert np.isfinite(pred.action.position).all() and np.isclose(np.linalg.norm(pred.action.quaternion), 1.0)


def test_rotation_reader_setting_is_checked():
    with pytest.raises(ConfigError, match="network.rotation_reader"):
        NetworkConfig(rotation_reader="cnn")
    with pytest.raises(ConfigError, match="rotation_reader"):
        load_config("cpu-small", ["network.rotation_reader=flat"])
    assert load_config("rvt", CONV).network.rotation_reader == "conv"
    assert NetworkConfig().rotation_reader == "pooled"


def test_the_averaging_reader_reads_the_views_maps_averaged_over_positions():
    """``pool="average"``: the linear layer takes 64 values per view (each map's mean), so the same
    object shifted by the CNN's total stride (8 pixels), away from the borders, reads exactly the
    same, where the flattened layout reads it differently."""
    torch.manual_seed(0)
    S = 40
    average, flatten = LayoutReader(5, 4, S, hidden=16, pool="average"), LayoutReader(5, 4, S, hidden=16)
    assert average.project[0].in_features == 5 * 64
    for module in average.cnn:  # large biases: a border cell that saw the object would not cancel out
        if isinstance(module, torch.nn.Conv2d):
            torch.nn.init.normal_(module.bias, std=1.0)
    blob = torch.zeros(2, 5, 4, S, S)
    blob[..., 9:15, 9:15] = torch.randn(2, 5, 4, 6, 6)  # inside the interior cells of the 5 x 5 map
    shifted = torch.roll(blob, shifts=(8, 8), dims=(-2, -1))
    torch.testing.assert_close(average(shifted), average(blob), atol=1e-5, rtol=1e-5)
    assert (flatten(shifted) - flatten(blob)).abs().max() > 1e-3
    # value check against the functional convolutions, averaged by hand
    convs = [m for m in average.cnn if isinstance(m, torch.nn.Conv2d)]
    per_view = []
    for v in range(5):
        x = blob[:, v]
        for conv in convs:
            x = F.gelu(F.conv2d(x, conv.weight, conv.bias, stride=conv.stride, padding=conv.padding))
        per_view.append(x.mean((2, 3)))
    linear = average.project[0]
    reference = F.gelu(torch.cat(per_view, 1) @ linear.weight.T + linear.bias)
    torch.testing.assert_close(average(blob), reference, atol=1e-5, rtol=1e-5)


def test_the_reader_pool_reaches_every_reader_and_is_refused_without_one():
    config = load_config("cpu-small", [*CONV, "network.rotation_reader_pool=average"])
    policy = VIHEPolicy(config)
    assert all(h.reader.pool == "average" and h.reader.project[0].in_features == 5 * 64 for h in policy.heads)
    window = load_config(
        "cpu-small",
        [
            "network.rotation_reader=window",
            "network.in_hand_rotation_from_renders=true",
            "network.rotation_reader_pool=average",
        ],
    )
    heads = VIHEPolicy(window).heads
    assert all(h.reader.pool == "average" for h in heads)
    assert all(h.render_rotation[0].pool == "average" for h in heads[1:])
    with pytest.raises(ConfigError, match="rotation_reader_pool.*rotation_reader=conv or window"):
        load_config("cpu-small", ["network.rotation_reader_pool=average"])
    with pytest.raises(ConfigError, match="rotation_reader_pool: expected"):
        load_config("cpu-small", [*CONV, "network.rotation_reader_pool=max"])
