"""Candidate-point translation, heatmap targets and the classification losses."""

from __future__ import annotations

import pytest
import torch

from vihe.policies.vihe.heads import (
    best_candidate,
    candidate_grid,
    candidate_scores,
    classification_losses,
    heatmap_loss,
    heatmap_targets,
    location_weights,
)
from vihe.rendering.rigs import cube_rig


def _brute_force_scores(heatmap, placement, r):
    """Project every candidate through the rig's cameras and gather, point by point."""
    B, V, S, _ = heatmap.shape
    g = candidate_grid(r)
    pts = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(1, -1, 3).double()
    cams = cube_rig(torch.eye(4, dtype=torch.float64)[None], 1.0, S, placement)
    uv, depth = cams.project(pts)
    near, far = cams.near[..., None], cams.far[..., None]
    visible = (depth >= near - 1e-9) & (depth <= far + 1e-9)  # (1, V, M)
    idx = torch.round(uv).clamp(0, S - 1).long()
    probs = torch.softmax(heatmap.flatten(2), -1).view(B, V, S, S) * S * S
    total = torch.zeros(B, pts.shape[1])
    for v in range(V):
        vals = probs[:, v, idx[0, v, :, 1], idx[0, v, :, 0]]
        total += vals * visible[0, v].float()
    return (total / visible[0].float().sum(0).clamp(min=1)).view(B, r, r, r)


@pytest.mark.parametrize("placement", ["outside_in", "inside_out"])
# Sizes where no candidate projects exactly onto a pixel border (ties round either way).
@pytest.mark.parametrize("r,S", [(8, 8), (8, 10), (12, 10), (16, 12)])
def test_separable_candidate_scores_equal_point_by_point_projection(placement, r, S):
    heat = torch.randn(2, 5, S, S, generator=torch.Generator().manual_seed(r * S))
    torch.testing.assert_close(
        candidate_scores(heat, placement, r), _brute_force_scores(heat, placement, r), atol=1e-4, rtol=1e-5
    )


@pytest.mark.parametrize("placement", ["outside_in", "inside_out"])
def test_best_candidate_recovers_a_point_from_its_projections(placement):
    S = r = 24
    g = torch.Generator().manual_seed(3)
    lim = 0.9
    point = (torch.rand(4, 3, generator=g) * 2 - 1) * lim
    cams = cube_rig(torch.eye(4)[None].expand(4, 4, 4), 1.0, S, placement)
    uv, _ = cams.project(point[:, None])
    targets = heatmap_targets(uv[:, :, 0], S, sigma=1.0, truncate=0.01)
    heat = torch.log(targets.view(4, 5, S, S) + 1e-6)
    found = best_candidate(heat, placement, r)
    assert (found - point).abs().max() < 2.0 / r + 1e-6  # within one grid cell


def test_heatmap_targets_are_truncated_normalised_gaussians():
    uv = torch.tensor([[[10.0, 5.0], [3.3, 7.6]]])
    t = heatmap_targets(uv, 16, sigma=1.5, truncate=0.01).view(1, 2, 16, 16)
    torch.testing.assert_close(t.sum((-1, -2)), torch.ones(1, 2))
    assert t[0, 0].argmax() == 5 * 16 + 10  # row 5 (v), column 10 (u)
    assert (t[0, 0, 0] == 0).all()  # truncated far from the centre
    # The loss is minimal when the logits are the log-targets.
    logits = torch.log(t + 1e-9)
    vis = torch.ones(1, 2, dtype=torch.bool)
    assert heatmap_loss(logits, t.flatten(2), vis) < heatmap_loss(torch.zeros_like(logits), t.flatten(2), vis)
    # Views that do not see the target do not count.
    half = torch.tensor([[True, False]])
    torch.testing.assert_close(
        heatmap_loss(logits, t.flatten(2), half), heatmap_loss(logits[:, :1], t[:, :1].flatten(2), half[:, :1])
    )


def test_classification_losses_shapes_and_values():
    logits = {"rotation": torch.zeros(2, 3, 72), "open": torch.zeros(2, 2), "collision": torch.zeros(2, 2)}
    out = classification_losses(logits, torch.zeros(2, 3, dtype=torch.long), torch.tensor([0, 1]), torch.tensor([1, 1]))
    torch.testing.assert_close(out["rotation"], torch.full((2,), 3 * torch.log(torch.tensor(72.0)).item()))
    torch.testing.assert_close(out["open"], torch.full((2,), torch.log(torch.tensor(2.0)).item()))


def test_location_weights_peak_at_the_projection_and_vanish_where_unseen():
    """The pooling weights of a point: a normalised Gaussian at its pixel in every view that sees
    it (inside-out: the views looking towards it), all zero in the others."""
    S = 16
    T = torch.eye(4)[None].repeat(2, 1, 1)
    cams = cube_rig(T, 0.2, S, "inside_out")
    point = torch.tensor([[0.052, -0.031, 0.083], [-0.071, 0.022, -0.013]])  # off pixel borders
    weights = location_weights(cams, point, sigma=1.5, truncate=0.01)
    assert weights.shape == (2, 5, S * S)
    uv, depth = cams.project(point[:, None])
    seen = cams.in_view(uv, depth)[..., 0]
    assert seen.any(-1).all() and (~seen).any()
    sums = weights.sum(-1)
    torch.testing.assert_close(sums[seen], torch.ones(int(seen.sum())))
    assert (sums[~seen] == 0).all()
    peak = weights.argmax(-1)
    pixel = torch.round(uv[:, :, 0]).long()
    assert ((peak % S == pixel[..., 0]) & (peak // S == pixel[..., 1]))[seen].all()


def test_soft_rotation_loss_is_the_cross_entropy_against_the_soft_targets():
    """One-hot soft targets give the plain class CE; a spread target costs a near miss less than a
    far one."""
    from vihe.geometry.se3 import span_bins_soft

    g = torch.Generator().manual_seed(1)
    logits = {"rotation": torch.randn(4, 3, 72, generator=g), "open": torch.zeros(4, 2), "collision": torch.zeros(4, 2)}
    bins = torch.randint(0, 72, (4, 3), generator=g)
    onehot = torch.nn.functional.one_hot(bins, 72).float()
    plain = classification_losses(logits, bins, torch.zeros(4), torch.zeros(4))
    soft = classification_losses(logits, bins, torch.zeros(4), torch.zeros(4), onehot)
    torch.testing.assert_close(soft["rotation"], plain["rotation"])
    target = span_bins_soft(torch.zeros(1, 3, dtype=torch.float64), 72, 360.0, 5.0)  # classes about bin 36
    near = {"rotation": torch.nn.functional.one_hot(torch.full((1, 3), 37), 72).float() * 10}
    far = {"rotation": torch.nn.functional.one_hot(torch.full((1, 3), 50), 72).float() * 10}
    for d in (near, far):
        d.update(open=torch.zeros(1, 2), collision=torch.zeros(1, 2))
    zero = torch.zeros(1, dtype=torch.long)
    lo = classification_losses(near, zero.expand(1, 3), zero, zero, target)["rotation"]
    hi = classification_losses(far, zero.expand(1, 3), zero, zero, target)["rotation"]
    assert lo < hi


def test_head_input_norm_puts_every_pooled_input_at_unit_scale_and_keeps_its_statistics():
    from vihe.policies.vihe.heads import ActionHead

    torch.manual_seed(0)
    B, V, F, S, dim = 16, 5, 4, 6, 8
    head = ActionHead(V, F, dim, hidden=16, n_bins=12, input_norm="batch")
    plain = ActionHead(V, F, dim, hidden=16, n_bins=12)
    assert plain.input_norm is None
    heatmap, pooled = torch.randn(B, V, S, S), torch.randn(B, dim)
    features = torch.randn(B, V, F, S, S) * torch.logspace(-1, 1, F)[:, None, None]  # channels 100x apart
    seen = []
    head.mlp[0].register_forward_hook(lambda m, args, out: seen.append(args[0]))
    head.train()
    x = head.pooled_inputs(heatmap, features, pooled)
    head(heatmap, features, pooled)
    normalised = seen[-1]
    assert torch.allclose(normalised.mean(0), torch.zeros(x.shape[1]), atol=1e-5)
    variance = normalised.var(0, unbiased=False)  # 1 but for BatchNorm's eps against the smallest channels
    assert x.var(0).max() / x.var(0).min() > 1000 and ((variance > 0.9) & (variance < 1.0 + 1e-4)).all()
    assert head.input_norm.num_batches_tracked.item() == 1
    # acting reads the running statistics, not the batch: one scene decides alone
    head.eval()
    one = head(heatmap[:1], features[:1], pooled[:1])["rotation"]
    assert torch.allclose(one, head(heatmap, features, pooled)["rotation"][:1], atol=1e-5)


def test_running_standardize_uses_the_same_statistics_in_training_and_acting():
    from vihe.policies.vihe.heads import RunningStandardize

    torch.manual_seed(0)
    norm = RunningStandardize(3, momentum=0.5)
    first = torch.randn(64, 3) * torch.tensor([0.01, 1.0, 100.0]) + 5
    out = norm(first)  # the first batch sets the statistics outright
    assert torch.allclose(out.mean(0), torch.zeros(3), atol=1e-4)
    assert torch.allclose(out.var(0, unbiased=False), torch.ones(3), atol=0.02)  # eps against the 0.01 scale
    second = torch.randn(64, 3)
    mean, var = norm.mean.clone(), norm.var.clone()
    trained = norm(second)  # moved by the momentum, not replaced
    assert torch.allclose(norm.mean, 0.5 * mean + 0.5 * second.mean(0), atol=1e-6)
    norm.eval()
    assert torch.equal(norm(second), trained)  # acting: the statistics training last used
    assert norm.batches.item() == 2 and torch.allclose(norm.var, 0.5 * var + 0.5 * second.var(0, unbiased=False))


def test_a_policy_with_standardised_head_inputs_saves_and_loads_its_statistics(tmp_path):
    from vihe.policies.vihe.configuration import load_config
    from vihe.policies.vihe.policy import VIHEPolicy

    torch.manual_seed(0)
    policy = VIHEPolicy(load_config("cpu-small", ["network.head_input_norm=running"]))
    norm = policy.heads[1].input_norm
    norm.train()
    norm(torch.randn(4, norm.mean.shape[0]) * 3 + 1)  # statistics a fresh policy does not have
    policy.save_pretrained(tmp_path)
    loaded = VIHEPolicy.from_pretrained(tmp_path)
    assert loaded.config.network.head_input_norm == "running"
    for key, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    assert loaded.heads[1].input_norm.batches.item() == 1
