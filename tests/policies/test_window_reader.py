"""The window rotation reader (``network.rotation_reader=window``): each view's input channels and
decoder features in a window centred on the stage's position, through the layout-keeping CNN."""

from __future__ import annotations

import pytest
import torch

from vihe.errors import ConfigError
from vihe.policies.vihe.configuration import load_config
from vihe.policies.vihe.heads import crop_windows
from vihe.policies.vihe.policy import VIHEPolicy
from vihe.testing import TINY_POLICY

from .test_policy import _fake_batch

WINDOW = ["network.rotation_reader=window", "network.rotation_window=12"]


def test_a_window_is_centred_on_its_pixel_and_zero_beyond_the_image_and_in_unseen_views():
    S, size = 10, 4
    images = torch.arange(2 * 2 * 1 * S * S, dtype=torch.float32).view(2, 2, 1, S, S) + 1  # every pixel its own value
    uv = torch.tensor([[[5.2, 3.8], [0.0, 0.0]], [[9.4, 9.6], [4.0, 4.0]]])  # (column, row)
    seen = torch.tensor([[True, True], [True, False]])
    w = crop_windows(images, uv, seen, size)
    assert w.shape == (2, 2, 1, size, size)
    # window rows/columns are centre + (-2, -1, 0, 1): centre (column 5, row 4)
    torch.testing.assert_close(w[0, 0, 0], images[0, 0, 0, 2:6, 3:7])
    # at the corner pixel (0, 0): only the lower-right 2 x 2 lies on the image
    expected = torch.zeros(size, size)
    expected[2:, 2:] = images[0, 1, 0, 0:2, 0:2]
    torch.testing.assert_close(w[0, 1, 0], expected)
    # centre (9, 10) rounds past the last row: rows 8, 9 exist, columns 7..9 exist
    expected = torch.zeros(size, size)
    expected[:2, :3] = images[1, 0, 0, 8:10, 7:10]
    torch.testing.assert_close(w[1, 0, 0], expected)
    assert (w[1, 1] == 0).all()  # a view that does not see the position reads nothing


def test_the_window_passes_gradient_to_the_pixels_it_shows_only():
    images = torch.randn(1, 1, 3, 8, 8, requires_grad=True)
    w = crop_windows(images, torch.tensor([[[2.0, 5.0]]]), torch.tensor([[True]]), 3)
    w.sum().backward()
    grad = images.grad[0, 0, 0]
    assert grad[4:7, 1:4].eq(1).all() and grad.sum() == 9


def _window_policy(extra=()):
    torch.manual_seed(0)
    return VIHEPolicy(load_config("cpu-small", [*TINY_POLICY, *WINDOW, *extra]))


def test_training_reads_windows_at_the_true_position_and_acting_at_the_decoded_one():
    policy = _window_policy()
    batch = _fake_batch(policy.config)
    captured = []
    hooks = [h.reader.register_forward_hook(lambda m, args, out: captured.append(args[0])) for h in policy.heads]
    loss, _ = policy(batch, generator=torch.Generator().manual_seed(1))
    assert torch.isfinite(loss)
    S, c = policy.config.rig.image_size, policy.config.network.rotation_window // 2
    # channels 8 and 9 of the network input are each pixel's column and row, linspace(-1, 1)
    # (vihe.policies.vihe.modeling.stage_input): the window's centre element tells its pixel.
    results = policy.run_stages(
        batch["points"],
        batch["colors"],
        batch["valid"],
        batch["proprio"],
        batch["language"],
        1,
        None,
        predict=False,
        target_position=batch["pose"][:, :3],
    )
    uv, depth = results[0].cameras.project(batch["pose"][:, None, :3])
    seen = results[0].cameras.in_view(uv, depth)[..., 0]
    window = captured[-1].view(2, 5, -1, 2 * c, 2 * c)  # stage 0 of run_stages above
    centre = window[:, :, 8:10, c, c].float()
    expected = uv[:, :, 0].round().clamp(0, S - 1) * 2 / (S - 1) - 1
    assert seen.any()
    torch.testing.assert_close(centre[seen], expected[seen], atol=1e-5, rtol=0)
    # acting: at the stage's decoded position
    captured.clear()
    policy.eval()
    acted = policy.act(batch["points"], batch["colors"], batch["valid"], batch["proprio"], batch["language"])
    uv, depth = acted[0].cameras.project(acted[0].pose[:, None, :3])
    seen = acted[0].cameras.in_view(uv, depth)[..., 0]
    centre = captured[0].view(2, 5, -1, 2 * c, 2 * c)[:, :, 8:10, c, c].float()
    expected = uv[:, :, 0].round().clamp(0, S - 1) * 2 / (S - 1) - 1
    torch.testing.assert_close(centre[seen], expected[seen], atol=1e-5, rtol=0)
    for h in hooks:
        h.remove()


def test_rig_centred_windows_sit_where_each_in_hand_rig_is_attached_whatever_the_target():
    policy = _window_policy(["network.rotation_window_centre=rig"])
    policy.eval()
    batch = _fake_batch(policy.config)
    captured = []
    hooks = [h.reader.register_forward_hook(lambda m, args, out: captured.append(args[0])) for h in policy.heads]
    acted = policy.act(batch["points"], batch["colors"], batch["valid"], batch["proprio"], batch["language"])
    S, c = policy.config.rig.image_size, policy.config.network.rotation_window // 2
    for stage, anchor in ((0, acted[0].pose), (1, acted[0].pose), (2, acted[1].pose)):
        # stage 0 at its own decoded position; stage s >= 1 where its rig hangs (stage s-1's answer)
        uv, depth = acted[stage].cameras.project(anchor[:, None, :3])
        seen = acted[stage].cameras.in_view(uv, depth)[..., 0]
        centre = captured[stage].view(2, 5, -1, 2 * c, 2 * c)[:, :, 8:10, c, c].float()
        expected = uv[:, :, 0].round().clamp(0, S - 1) * 2 / (S - 1) - 1
        assert seen.any()
        torch.testing.assert_close(centre[seen], expected[seen], atol=1e-5, rtol=0)
    # in training too: a target position moves stage 0's windows and none of the in-hand stages'
    args = (batch["points"], batch["colors"], batch["valid"], batch["proprio"], batch["language"], 3)
    rig = batch["pose"].clone()
    answers = []
    for target in (batch["pose"][:, :3], batch["pose"][:, :3] + 0.05):
        captured.clear()
        policy.run_stages(*args, lambda _s, _p: rig, predict=False, target_position=target)
        answers.append(list(captured))
    first = answers[0]
    assert (captured[0] - first[0]).abs().max() > 1e-3
    for stage in (1, 2):
        torch.testing.assert_close(captured[stage], first[stage])
    for h in hooks:
        h.remove()
    with pytest.raises(ConfigError, match="rotation_window_centre.*rotation_reader=window"):
        load_config("cpu-small", [*TINY_POLICY, "network.rotation_window_centre=rig"])


def test_a_tiny_window_policy_trains_and_its_readers_learn():
    policy = _window_policy(["action.refinement_rotation_head=continuous"])
    batch = _fake_batch(policy.config)
    loss, _ = policy(batch, generator=torch.Generator().manual_seed(0))
    loss.backward()
    for stage, head in enumerate(policy.heads):
        grads = [p.grad for p in head.reader.parameters()]
        assert all(g is not None and torch.isfinite(g).all() for g in grads), stage
        assert any(g.abs().sum() > 0 for g in grads), stage
    # the decoder features reach the loss through the windows too
    assert policy.network.decoder.refine[-1].weight.grad.abs().sum() > 0


def test_window_settings_are_checked():
    with pytest.raises(ConfigError, match="rotation_window"):
        load_config("cpu-small", [*TINY_POLICY, "network.rotation_reader=window", "network.rotation_window=64"])
    with pytest.raises(ConfigError, match="rotation_window"):
        load_config("cpu-small", ["network.rotation_window=0"])
    with pytest.raises(ConfigError, match="rotation_reader"):
        load_config("cpu-small", ["network.rotation_reader=crop"])
    default = VIHEPolicy(load_config("cpu-small", TINY_POLICY))
    assert not any("reader" in k for k in default.state_dict())


def test_with_windows_the_residual_correction_is_read_from_the_windows_alone():
    policy = _window_policy(["action.refinement_rotation_head=continuous"])
    head = policy.heads[1]
    inputs = {}
    head.residual_rotation.register_forward_hook(lambda m, args, out: inputs.update(x=args[0]))
    head.reader.register_forward_hook(lambda m, args, out: inputs.update(read=out))
    batch = _fake_batch(policy.config)
    policy(batch, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(inputs["x"], inputs["read"])


def test_a_window_policy_widened_from_a_pooled_one_answers_exactly_as_it_did():
    # training.init_reshaped=widen: the heads' first layers keep the source's columns and start the
    # window features' columns at zero, so the fine-tune starts from the source's behaviour.
    from vihe.checkpoint import load_matching

    torch.manual_seed(3)
    source = VIHEPolicy(load_config("cpu-small", list(TINY_POLICY)))
    widened = _window_policy()
    report = load_matching(widened, source.state_dict(), "source", reshaped="widen")
    assert report["widened"] == [f"heads.{i}.mlp.0.weight" for i in range(len(widened.heads))]
    assert report["reshaped"] == [] and set(report["fresh"]) == set(widened.state_dict()) - set(source.state_dict())
    for name in report["widened"]:
        old, new = source.state_dict()[name], widened.state_dict()[name]
        assert torch.equal(new[:, : old.shape[1]], old) and torch.equal(
            new[:, old.shape[1] :], torch.zeros_like(new[:, old.shape[1] :])
        )
    batch = _fake_batch(source.config)
    source.eval(), widened.eval()
    with torch.no_grad():
        a = source.act(batch["points"], batch["colors"], batch["valid"], batch["proprio"], batch["language"])
        b = widened.act(batch["points"], batch["colors"], batch["valid"], batch["proprio"], batch["language"])
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(y.pose, x.pose, atol=0, rtol=0)
        for key in x.logits:
            torch.testing.assert_close(y.logits[key], x.logits[key], atol=0, rtol=0, msg=key)
    # not vacuous: the same weights with the new columns non-zero answer otherwise
    with torch.no_grad():
        for name in report["widened"]:
            widened.get_submodule(name.rpartition(".")[0]).weight[:, width_of(source, name) :].normal_()
        c = widened.act(batch["points"], batch["colors"], batch["valid"], batch["proprio"], batch["language"])
    assert any(not torch.equal(x.logits["rotation"], z.logits["rotation"]) for x, z in zip(a, c))
    load_matching(widened, source.state_dict(), "source", reshaped="widen")
    # and training moves the zero columns: the reader starts to count from the first step
    widened.train()
    loss, _ = widened(batch, generator=torch.Generator().manual_seed(0))
    loss.backward()
    for name in report["widened"]:
        module = widened.get_submodule(name.rpartition(".")[0])
        assert module.weight.grad[:, width_of(source, name) :].abs().sum() > 0, name


def width_of(policy, name):
    return policy.state_dict()[name].shape[1]


def test_widening_refuses_what_is_not_more_input_columns():
    from vihe.checkpoint import load_matching
    from vihe.errors import VIHEError

    torch.manual_seed(3)
    pooled = VIHEPolicy(load_config("cpu-small", list(TINY_POLICY)))
    for target, source in (
        (pooled, _window_policy()),  # fewer inputs
        (VIHEPolicy(load_config("cpu-small", [*TINY_POLICY, "network.conv_kernel=5"])), pooled),  # a wider kernel
        (VIHEPolicy(load_config("cpu-small", [*TINY_POLICY, "network.dim=64"])), pooled),  # wider norms, outputs
    ):
        with pytest.raises(VIHEError, match=r"other than more input columns .*init_reshaped=fresh"):
            load_matching(target, source.state_dict(), "source", reshaped="widen")


def test_widening_refuses_a_continuous_correction_that_would_read_the_new_windows(tmp_path):
    from vihe.errors import VIHEError
    from vihe.training.loop import initialise_from

    continuous = ["action.refinement_rotation_head=continuous"]
    torch.manual_seed(3)
    VIHEPolicy(load_config("cpu-small", [*TINY_POLICY, *continuous])).save_pretrained(tmp_path / "source")
    with pytest.raises(VIHEError, match="continuous .*init_reshaped=fresh"):
        initialise_from(_window_policy(continuous), str(tmp_path / "source"), reshaped="widen")
    initialise_from(_window_policy(continuous), str(tmp_path / "source"), reshaped="fresh")


RENDERS = ["network.in_hand_rotation_from_renders=true"]


def test_in_hand_rotation_from_renders_reads_the_windows_render_channels_alone():
    from vihe.policies.vihe.modeling import INPUT_CHANNELS

    policy = _window_policy(RENDERS)
    assert policy.heads[0].render_rotation is None  # stage 0 keeps the shared MLP's rotation
    assert all(h.render_rotation is not None for h in policy.heads[1:])
    head = policy.heads[1].eval()
    F, w = policy.config.network.feature_channels, policy.config.network.rotation_window
    g = torch.Generator().manual_seed(0)
    heatmap, features = torch.randn(2, 5, 16, 16, generator=g), torch.randn(2, 5, F, 16, 16, generator=g)
    pooled = torch.randn(2, policy.config.network.dim, generator=g)
    window = torch.randn(2, 5, INPUT_CHANNELS + F, w, w, generator=g)
    with torch.no_grad():
        base = head(heatmap, features, pooled, window=window)
        # everything but the renders changed: the decoder features, their windows, the pooled tokens
        other = window.clone()
        other[:, :, INPUT_CHANNELS:] += 1.0
        moved = head(heatmap.flip(-1), features * 2 + 1, pooled + 1, window=other)
        torch.testing.assert_close(moved["rotation"], base["rotation"], atol=0, rtol=0)
        assert not torch.equal(moved["open"], base["open"])  # the shared MLP still reads them
        renders = window.clone()
        renders[:, :, :INPUT_CHANNELS] += 1.0
        assert not torch.equal(head(heatmap, features, pooled, window=renders)["rotation"], base["rotation"])
    # it trains: the render reader gets gradient from the rotation loss
    policy.train()
    loss, _ = policy(_fake_batch(policy.config), generator=torch.Generator().manual_seed(0))
    loss.backward()
    grads = [p.grad for p in policy.heads[2].render_rotation.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads) and any(g.abs().sum() > 0 for g in grads)


def test_in_hand_rotation_from_renders_is_refused_where_it_cannot_be():
    with pytest.raises(ConfigError, match="in_hand_rotation_from_renders.*rotation_reader=window"):
        load_config("cpu-small", [*TINY_POLICY, *RENDERS])
    for other in ("action.rotation_head=autoregressive", "action.refinement_rotation_head=continuous"):
        with pytest.raises(ConfigError, match="in_hand_rotation_from_renders.*independent"):
            load_config("cpu-small", [*TINY_POLICY, *WINDOW, *RENDERS, other])


def test_position_jitter_moves_each_stages_reading_position_by_its_share_of_the_half_size():
    policy = _window_policy(["augmentation.position_jitter=0.1"])
    truth = torch.tensor([[0.1, -0.2, 0.3]]).expand(20000, 3)
    at = policy.reading_positions(truth, torch.Generator().manual_seed(4))
    for stage, half in ((0, 0.5), (2, 0.125)):
        moved = at(stage, half, None)
        std = (moved - truth).std(0)
        torch.testing.assert_close(std, torch.full((3,), 0.1 * half), rtol=0.03, atol=0)
        assert (moved - truth).mean(0).abs().max() < 0.1 * half * 0.05  # centred on the truth
    expected = truth + torch.randn(truth.shape, generator=torch.Generator().manual_seed(4)) * 0.1 * 0.5
    at = policy.reading_positions(truth, torch.Generator().manual_seed(4))
    torch.testing.assert_close(at(0, 0.5, None), expected)
    plain = _window_policy()
    assert plain.reading_positions(truth, None) is truth  # off: the exact truth, as ever
    with pytest.raises(ConfigError, match="position_jitter"):
        load_config("cpu-small", ["augmentation.position_jitter=-0.1"])
    with pytest.raises(ConfigError, match="position_jitter.*read at no position"):
        load_config("cpu-small", [*TINY_POLICY, "augmentation.position_jitter=0.1"])  # the pooled reader


def test_training_with_position_jitter_reads_windows_off_the_true_position():
    torch.manual_seed(0)
    policy = _window_policy(["augmentation.position_jitter=0.2"])
    batch = _fake_batch(policy.config)
    captured = []
    hook = policy.heads[0].reader.register_forward_hook(lambda m, args, out: captured.append(args[0]))
    policy(batch, generator=torch.Generator().manual_seed(1))
    hook.remove()
    results = policy.run_stages(
        batch["points"], batch["colors"], batch["valid"], batch["proprio"], batch["language"], 1, None, predict=False
    )
    S, c = policy.config.rig.image_size, policy.config.network.rotation_window // 2
    uv, depth = results[0].cameras.project(batch["pose"][:, None, :3])
    seen = results[0].cameras.in_view(uv, depth)[..., 0]
    centre = captured[0].view(2, 5, -1, 2 * c, 2 * c)[:, :, 8:10, c, c].float()
    at_truth = uv[:, :, 0].round().clamp(0, S - 1) * 2 / (S - 1) - 1
    # 0.2 of the workspace's half size: about 10 cm, several pixels of a 16-pixel view
    assert seen.any() and (centre[seen] - at_truth[seen]).abs().max() > 2.5 * 2 / (S - 1)


def test_own_position_reads_a_samples_decoded_position_with_its_probability_after_the_jitter():
    policy = _window_policy(["augmentation.position_own_prediction=0.3", "augmentation.position_jitter=0.1"])
    truth = torch.tensor([[0.1, -0.2, 0.3]]).expand(20000, 3)
    decoded = torch.tensor([[-0.3, 0.0, 0.05]]).expand(20000, 3)
    where = policy.reading_positions(truth, torch.Generator().manual_seed(4))(2, 0.125, lambda: decoded)
    own = (where == decoded).all(1)
    assert abs(own.float().mean().item() - 0.3) < 0.015
    # the others keep the jitter's draw, as without the switch (the same noise, drawn first)
    g = torch.Generator().manual_seed(4)
    jittered = truth + torch.randn(truth.shape, generator=g) * 0.1 * 0.125
    torch.testing.assert_close(where[~own], jittered[~own])
    torch.testing.assert_close(own, torch.rand(20000, generator=g) < 0.3)
    with pytest.raises(ConfigError, match="position_own_prediction"):
        load_config("cpu-small", [*TINY_POLICY, *WINDOW, "augmentation.position_own_prediction=1.5"])
    with pytest.raises(ConfigError, match="position_own_prediction.*read at no position"):
        load_config("cpu-small", [*TINY_POLICY, "augmentation.position_own_prediction=0.5"])


def test_training_with_own_position_reads_the_windows_acting_reads():
    """``position_own_prediction=1``: stage 0 reads in training the very windows it reads when
    acting (no dropout, so the two forwards agree), not the ones at the truth."""
    extra = ["augmentation.position_own_prediction=1", "network.dropout=0", "augmentation.in_hand=false"]
    policy = _window_policy(extra)
    batch = _fake_batch(policy.config)
    captured = []
    hook = policy.heads[0].reader.register_forward_hook(lambda m, args, out: captured.append(args[0]))
    policy(batch, generator=torch.Generator().manual_seed(1))
    args = (batch["points"], batch["colors"], batch["valid"], batch["proprio"], batch["language"], 1, None)
    policy.run_stages(*args, predict=False)  # acting: at the decoded position
    policy.run_stages(*args, predict=False, target_position=batch["pose"][:, :3])  # at the truth
    hook.remove()
    torch.testing.assert_close(captured[0], captured[1])
    assert (captured[0] - captured[2]).abs().max() > 1e-3


def test_widening_refuses_a_source_without_the_render_rotation_head(tmp_path):
    from vihe.errors import VIHEError
    from vihe.training.loop import initialise_from

    torch.manual_seed(3)
    VIHEPolicy(load_config("cpu-small", list(TINY_POLICY))).save_pretrained(tmp_path / "source")
    with pytest.raises(VIHEError, match="in_hand_rotation_from_renders.*init_reshaped=fresh"):
        initialise_from(_window_policy(RENDERS), str(tmp_path / "source"), reshaped="widen")
    report = initialise_from(_window_policy(RENDERS), str(tmp_path / "source"), reshaped="fresh")
    assert any("render_rotation" in name for name in report["fresh"])
