"""The stage-masked transformer against an explicit masked softmax; RoPE; the mask's effect."""

from __future__ import annotations

import math

import pytest
import torch

from vihe.policies.vihe.modeling import INPUT_CHANNELS, Rotary3D, StageCache, VIHENetwork, apply_rotary


def _inputs(config, stages, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    S, p = config.rig.image_size, config.network.patch_size
    T = (S // p) ** 2
    images = [torch.randn(B, 5, INPUT_CHANNELS, S, S, generator=g) for _ in range(stages)]
    positions = [torch.rand(B, 5, T, 3, generator=g) * 2 - 1 for _ in range(stages)]
    proprio = torch.randn(B, 4, generator=g)
    language = torch.randn(B, config.language.max_tokens, config.language.embedding_dim, generator=g)
    return images, positions, proprio, language


def _incremental(net, images, positions, proprio, language):
    cache = StageCache()
    return [net.forward_stage(s, images[s], positions[s], proprio, cache, language) for s in range(len(images))]


def _reference(net, images, positions, proprio, language):
    """One pass over the whole sequence with an explicit (N, N) mask and a plain softmax."""
    tokens, pos, groups, is_lang, stems, sizes = [], [], [], [], [], []
    B = proprio.shape[0]
    for s, (img, ps) in enumerate(zip(images, positions)):
        t, stem = net.patch_embed(img, proprio)
        V, T = t.shape[1:3]
        t = t + net.view_embed[s][None, :, None]
        if net.patch_pos is not None:  # learned per-patch positions (RVT; no RoPE)
            t = t + net.patch_pos[s][None]
        t = t.flatten(1, 2)
        p = ps.flatten(1, 2)
        if s == 0 or not net.cross_stage:
            lang = net.lang_proj(language) + net.lang_pos[: language.shape[1]]
            tokens.append(lang)
            groups += [s] * lang.shape[1]
            is_lang += [True] * lang.shape[1]
            if net.rotary is not None:
                pos.append(net.lang_rotary_pos[: lang.shape[1]].expand(B, -1, -1))
        tokens.append(t)
        pos.append(p)
        groups += [s] * t.shape[1]
        is_lang += [False] * t.shape[1]
        stems.append(stem)
        sizes.append((V, T))
    x = torch.cat(tokens, 1)
    rope = net.rotary(torch.cat(pos, 1)) if net.rotary is not None else None
    g = torch.tensor(groups)
    qi, kj = g[:, None], g[None, :]
    # A token sees its own and earlier stages (language = stage 0); without cross-stage attention
    # only its own stage (each stage then has its own copy of the language tokens).
    allowed = (kj <= qi) if net.cross_stage else (kj == qi)
    for block in net.blocks:
        q, k, v = block.qkv_heads(x, rope)
        scores = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
        scores = scores.masked_fill(~allowed, float("-inf"))
        x = block.finish(x, torch.softmax(scores, -1) @ v)
    x = net.norm(x)
    image = ~torch.tensor(is_lang)
    outs = []
    for s, ((V, T), stem) in enumerate(zip(sizes, stems)):
        part = x[:, image & (g == s)]
        heat, _ = net.decoder(part.unflatten(1, (V, T)), stem)
        outs.append(heat)
    return outs


@pytest.mark.parametrize("cross_stage", [True, False])
@pytest.mark.parametrize("rotary", [True, False])
def test_stagewise_fused_attention_equals_explicit_masked_reference(tiny_config, cross_stage, rotary):
    from vihe.config import apply_overrides

    cfg = apply_overrides(
        tiny_config,
        [f"network.cross_stage_attention={str(cross_stage).lower()}", f"network.rotary={str(rotary).lower()}"],
    )
    torch.manual_seed(0)
    net = VIHENetwork(cfg).eval()
    with torch.no_grad():
        net.lang_rotary_pos.normal_() if net.lang_rotary_pos is not None else None
        args = _inputs(cfg, 3)
        fast = _incremental(net, *args)
        ref = _reference(net, *args)
    for s in range(3):
        torch.testing.assert_close(fast[s]["heatmap"], ref[s], atol=2e-5, rtol=1e-4)


def test_without_rotary_the_tokens_get_learned_positions(tiny_config):
    """RVT's learned per-patch positions: on exactly when RoPE is off (``auto``), or forced."""
    from vihe.config import apply_overrides

    T = (tiny_config.rig.image_size // tiny_config.network.patch_size) ** 2
    for overrides, shape in (
        ([], None),
        (["network.rotary=false"], (3, 5, T, tiny_config.network.dim)),
        (["network.rotary=false", "network.learned_positions=off"], None),
        (["network.learned_positions=on"], (3, 5, T, tiny_config.network.dim)),
    ):
        net = VIHENetwork(apply_overrides(tiny_config, overrides))
        assert (None if net.patch_pos is None else tuple(net.patch_pos.shape)) == shape, overrides


def test_earlier_stages_never_see_later_ones_and_ablation_cuts_cross_stage(tiny_config):
    from vihe.config import apply_overrides

    torch.manual_seed(0)
    net = VIHENetwork(tiny_config).eval()
    images, positions, proprio, language = _inputs(tiny_config, 3)
    with torch.no_grad():
        base = _incremental(net, images, positions, proprio, language)
        changed = [images[0], images[1], images[2] + 1.0]
        other = _incremental(net, changed, positions, proprio, language)
        assert torch.equal(base[0]["heatmap"], other[0]["heatmap"])
        assert torch.equal(base[1]["heatmap"], other[1]["heatmap"])
        assert not torch.allclose(base[2]["heatmap"], other[2]["heatmap"])
        # With cross-stage attention, stage 1 depends on stage 0's images ...
        moved0 = _incremental(net, [images[0] + 1.0, images[1], images[2]], positions, proprio, language)
        assert not torch.allclose(base[1]["heatmap"], moved0[1]["heatmap"])
    # ... without it, it does not (but still on the language).
    cfg = apply_overrides(tiny_config, ["network.cross_stage_attention=false"])
    torch.manual_seed(0)
    net = VIHENetwork(cfg).eval()
    with torch.no_grad():
        a = _incremental(net, images, positions, proprio, language)
        b = _incremental(net, [images[0] + 1.0, images[1], images[2]], positions, proprio, language)
        c = _incremental(net, images, positions, proprio, language + 1.0)
    torch.testing.assert_close(a[1]["heatmap"], b[1]["heatmap"])
    assert not torch.allclose(a[1]["heatmap"], c[1]["heatmap"])


def test_rotary_encodes_relative_position_and_is_switchable(tiny_config):
    from vihe.config import apply_overrides

    rope = Rotary3D(24, 64.0)
    g = torch.Generator().manual_seed(1)
    q, k = torch.randn(1, 1, 1, 24, generator=g), torch.randn(1, 1, 1, 24, generator=g)
    pq, pk, shift = torch.rand(1, 1, 3, generator=g), torch.rand(1, 1, 3, generator=g), torch.rand(1, 1, 3, generator=g)

    def score(a, b):
        return (apply_rotary(q, *rope(a)) * apply_rotary(k, *rope(b))).sum()

    torch.testing.assert_close(score(pq, pk), score(pq + shift, pk + shift), atol=1e-4, rtol=1e-4)
    assert not torch.allclose(score(pq, pk), score(pq + shift, pk))
    torch.testing.assert_close(apply_rotary(q, *rope(pq)).norm(), q.norm())
    # Off: the patch positions no longer matter.
    images, positions, proprio, language = _inputs(tiny_config, 1)
    for rotary, should_change in ((True, True), (False, False)):
        cfg = apply_overrides(tiny_config, [f"network.rotary={str(rotary).lower()}"])
        torch.manual_seed(0)
        net = VIHENetwork(cfg).eval()
        with torch.no_grad():
            a = net.forward_stage(0, images[0], positions[0], proprio, StageCache(), language)["heatmap"]
            b = net.forward_stage(0, images[0], positions[0] * 0.5, proprio, StageCache(), language)["heatmap"]
        assert (not torch.allclose(a, b)) == should_change


def test_rope_needs_head_dim_multiple_of_six():
    from vihe.errors import ConfigError
    from vihe.policies.vihe.configuration import load_config

    with pytest.raises(ConfigError, match="multiple of 6"):
        load_config("cpu-small", ["network.head_dim=32"])
    assert load_config("cpu-small", ["network.head_dim=32", "network.rotary=false"]).network.head_dim == 32


def test_patch_matmul_equals_the_patchify_convolution():
    from vihe.policies.vihe.modeling import PatchEmbedding

    torch.manual_seed(0)
    embed = PatchEmbedding(stem=8, patch=4, proprio_channels=4, dim=16)
    stem = torch.randn(3, 8, 12, 12)
    reference = embed.patchify(stem).flatten(2).transpose(1, 2)
    for layout in (torch.contiguous_format, torch.channels_last):
        torch.testing.assert_close(embed.patches(stem.contiguous(memory_format=layout)), reference)


def test_bf16_cpu_attention_matches_the_fused_kernel():
    from vihe.policies.vihe.modeling import attention

    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 3, n, 12, generator=g) for n in (20, 33, 33))
    reference = torch.nn.functional.scaled_dot_product_attention(q, k, v)
    torch.testing.assert_close(attention(q, k, v, 0.0), reference)  # fp32: the fused kernel itself
    low = attention(q.bfloat16(), k.bfloat16(), v.bfloat16(), 0.0)  # the explicit matmuls
    assert low.dtype == torch.bfloat16
    torch.testing.assert_close(low.float(), reference, atol=3e-2, rtol=3e-2)
    # And the gradients, through the explicit path's softmax.
    qb = q.bfloat16().requires_grad_()
    attention(qb, k.bfloat16(), v.bfloat16(), 0.0).float().sum().backward()
    q32 = q.clone().requires_grad_()
    torch.nn.functional.scaled_dot_product_attention(q32, k, v).sum().backward()
    torch.testing.assert_close(qb.grad.float(), q32.grad, atol=5e-2, rtol=5e-2)


def test_the_rig_pose_input_reaches_the_in_hand_stages_only_when_switched_on(tiny_config):
    """With ``network.rig_pose_input`` the same stage-1 views under two rig poses give different
    outputs (the pose is an input), stage 0 does not take one, and a missing pose is an error;
    without it the pose is ignored."""
    from vihe.config import apply_overrides

    images, positions, proprio, language = _inputs(tiny_config, 2)
    g = torch.Generator().manual_seed(1)
    rig_a, rig_b = torch.randn(2, 12, generator=g), torch.randn(2, 12, generator=g)
    for on in (True, False):
        torch.manual_seed(0)
        net = VIHENetwork(apply_overrides(tiny_config, [f"network.rig_pose_input={str(on).lower()}"])).eval()
        assert (net.rig_embed is not None) == on
        outs = []
        with torch.no_grad():
            for rig in (rig_a, rig_b):
                cache = StageCache()
                net.forward_stage(0, images[0], positions[0], proprio, cache, language)
                outs.append(net.forward_stage(1, images[1], positions[1], proprio, cache, language, rig)["heatmap"])
        assert (not torch.allclose(outs[0], outs[1])) == on
        if on:
            cache = StageCache()
            net.forward_stage(0, images[0], positions[0], proprio, cache, language)
            with pytest.raises(ValueError, match="needs its rig pose"):
                net.forward_stage(1, images[1], positions[1], proprio, cache, language)


@pytest.mark.parametrize("kernel", [1, 3])
def test_the_decoders_conv_kernel_sets_how_far_a_stem_pixel_reaches(kernel):
    """``network.conv_kernel``: with tokens fixed, a change of the stem at one pixel moves the
    decoder's outputs within ``(2 (k - 1) + 1)^2`` pixels of it (two convolutions of kernel k)
    and nowhere else; with kernel 1 at that pixel alone."""
    from vihe.policies.vihe.modeling import HeatmapDecoder

    torch.manual_seed(0)
    decoder = HeatmapDecoder(dim=16, stem=8, patch=4, feature_channels=5, kernel=kernel).eval()
    tokens = torch.randn(1, 2, 9, 16)  # (B, V, T = 3 x 3 patches, dim): 12 x 12 pixel views
    stem = torch.randn(2, 8, 12, 12)
    moved = stem.clone()
    moved[0, :, 6, 5] += 1.0
    with torch.no_grad():
        (h0, f0), (h1, f1) = decoder(tokens, stem), decoder(tokens, moved)
    changed = ((h0 - h1).abs() > 0) | ((f0 - f1).abs() > 0).any(2)  # (B, V, H, W)
    reach = kernel - 1
    expected = torch.zeros_like(changed)
    expected[0, 0, 6 - reach : 7 + reach, 5 - reach : 6 + reach] = True
    assert torch.equal(changed, expected)


def test_the_kernel_1_decoder_is_the_unfolded_one_with_expand_and_its_first_convolution_composed():
    """With kernel 1 the decoder adds a stem projection instead of concatenating the stem and
    convolving: a reference decoder that concatenates (the kernel-3 structure with 1x1 kernels)
    gives the same outputs once ``expand`` absorbs its first convolution's token half."""
    import torch.nn.functional as F

    from vihe.policies.vihe.modeling import HeatmapDecoder

    torch.manual_seed(0)
    c, p, dim = 8, 4, 16
    decoder = HeatmapDecoder(dim=dim, stem=c, patch=p, feature_channels=5, kernel=1).double().eval()
    first = torch.nn.Conv2d(2 * c, c, 1).double()  # the reference's conv over cat(tokens, stem)
    expand = torch.nn.Linear(dim, c * p * p).double()
    W_tok, W_stem = first.weight[:, :c, 0, 0], first.weight[:, c:, 0, 0]  # (c, c) each
    with torch.no_grad():
        # expand's output channel (ch, i, j) is pixel_shuffle's channel ch at sub-pixel (i, j).
        W = expand.weight.unflatten(0, (c, p * p))  # (c, p*p, dim)
        decoder.expand.weight.copy_(torch.einsum("oc,cpd->opd", W_tok, W).flatten(0, 1))
        decoder.expand.bias.copy_((W_tok @ expand.bias.unflatten(0, (c, p * p))).flatten())
        decoder.stem_proj.weight.copy_(W_stem[..., None, None])
        decoder.stem_proj.bias.copy_(first.bias)
    tokens = torch.randn(2, 3, 9, dim, dtype=torch.double)  # (B, V, T, dim): 12 x 12 pixel views
    stem = torch.randn(6, c, 12, 12, dtype=torch.double)
    with torch.no_grad():
        heat, feat = decoder(tokens, stem)
        x = F.pixel_shuffle(expand(tokens.flatten(0, 1)).transpose(1, 2).unflatten(-1, (3, 3)), p)
        ref = decoder.refine(first(torch.cat((x, stem), 1))).unflatten(0, (2, 3))
    torch.testing.assert_close(heat, ref[:, :, 0], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(feat, ref[:, :, 1:], rtol=1e-10, atol=1e-10)
    convs = [m for m in decoder.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [m.in_channels for m in convs] == [c, c]  # no convolution reads the concatenation


def test_the_conv_kernel_must_be_odd_and_a_kernel_1_network_trains(tiny_config):
    from vihe.config import apply_overrides
    from vihe.errors import ConfigError
    from vihe.policies.vihe.configuration import load_config

    for bad in (0, 2):
        with pytest.raises(ConfigError, match="network.conv_kernel"):
            load_config("cpu-small", [f"network.conv_kernel={bad}"])
    net = VIHENetwork(apply_overrides(tiny_config, ["network.conv_kernel=1"]))
    assert all(m.kernel_size == (1, 1) for m in net.modules() if isinstance(m, torch.nn.Conv2d) and m.stride == (1, 1))
    images, positions, proprio, language = _inputs(tiny_config, 1)
    out = net.forward_stage(0, images[0], positions[0], proprio, StageCache(), language)
    (out["heatmap"].square().mean() + out["features"].square().mean()).backward()
    stem_conv = net.patch_embed.stem[2]
    assert stem_conv.weight.grad is not None and stem_conv.weight.grad.abs().sum() > 0


def test_language_film_starts_as_the_identity_and_scales_and_shifts_every_stem_channel(tiny_config):
    """``network.language_film``: zero-initialised it changes nothing (a trained network loads and
    answers as before); with weights, every stage's stem features are ``stem * (1 + gain) + bias``
    with gain and bias the linear map of the mean instruction token, per scene, and every stage's
    answer moves; the language is then needed at every stage."""
    from vihe.config import apply_overrides

    images, positions, proprio, language = _inputs(tiny_config, 3)
    torch.manual_seed(0)
    plain = VIHENetwork(tiny_config).eval()
    film = VIHENetwork(apply_overrides(tiny_config, ["network.language_film=true"])).eval()
    missing = film.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert sorted(missing) == ["lang_film.bias", "lang_film.weight"]
    C = tiny_config.network.stem_channels
    with torch.no_grad():
        before = _incremental(plain, images, positions, proprio, language)
        for x, y in zip(before, _incremental(film, images, positions, proprio, language)):
            torch.testing.assert_close(x["heatmap"], y["heatmap"], rtol=0, atol=0)
        g = torch.Generator().manual_seed(5)
        film.lang_film.weight.copy_(torch.randn(2 * C, language.shape[-1], generator=g) * 0.1)
        film.lang_film.bias.copy_(torch.randn(2 * C, generator=g) * 0.1)
        gain_bias = language.mean(1) @ film.lang_film.weight.T + film.lang_film.bias  # (B, 2C), by hand
        assert not torch.allclose(gain_bias[0], gain_bias[1])  # each scene its own words' gain
        seen = []  # what every stage hands the patch embedding
        hook = film.patch_embed.register_forward_hook(lambda m, args, out: seen.append(args[2]))
        after = _incremental(film, images, positions, proprio, language)
        hook.remove()
        assert len(seen) == 3
        for s, (x, y) in enumerate(zip(before, after)):
            torch.testing.assert_close(seen[s], gain_bias, rtol=1e-5, atol=1e-6)
            assert not torch.allclose(x["heatmap"], y["heatmap"]), s  # the words reach every stage
        gain, bias = gain_bias[:, :C], gain_bias[:, C:]
        V = images[1].shape[1]
        raw = film.patch_embed.stem(images[1].flatten(0, 1))  # (B * V, C, H, W), scene-major
        per_view = gain.repeat_interleave(V, 0)[:, :, None, None], bias.repeat_interleave(V, 0)[:, :, None, None]
        _, stem = film.patch_embed(images[1], proprio, gain_bias)
        torch.testing.assert_close(stem, raw * (1 + per_view[0]) + per_view[1], rtol=1e-5, atol=1e-5)
        cache = StageCache()
        film.forward_stage(0, images[0], positions[0], proprio, cache, language)
        with pytest.raises(ValueError, match="language_film"):
            film.forward_stage(1, images[1], positions[1], proprio, cache, None)
