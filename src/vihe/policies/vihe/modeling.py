"""The network F of VIHE: patch tokens of every stage, language tokens, stage-masked attention.

Token layout of one scene (``L`` language tokens, ``V`` views, ``T = (H / p)^2`` patches)::

    stage 0: [ language (L) | view 0 patches | ... | view V-1 patches ]
    stage s: [ view 0 patches | ... | view V-1 patches ]

The stage mask lets a token attend to its own and earlier stages only. With
``cross_stage_attention=False`` (the ablation) each stage is an independent sequence
``[language | its patches]``: the language tokens are repeated per stage, so no information
crosses stages, not even through the language tokens' states. Attention is computed
stage by stage: the queries of stage ``s`` attend to the cached keys/values of the visible
earlier stages plus their own with no mask at all, so the masked third of the attention matrix is
never computed (:func:`attention`: PyTorch's fused kernel; explicit matmuls in bf16 on the CPU).
The same incremental pass serves training (all poses known) and acting (each stage's pose comes
from the previous stage), so there is one stage loop; ``tests/policies/test_modeling.py`` checks
it against an explicit masked softmax over the whole sequence.

One module on purpose: every part here (rotary encoding, attention with its stage cache, patch
embedding, heatmap decoder, and the three functions at the end that shape a render and a rig pose
into what the network reads) serves :meth:`VIHENetwork.forward_stage` alone and shares the one
token layout above; split by part, each file would restate that layout. The action heads, which
read the network's outputs, are ``heads.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from vihe.policies.vihe.configuration import VIHEConfig

Tensor = torch.Tensor

INPUT_CHANNELS = 10
"""Per-pixel network input: rgb (3), depth (1), rig-frame xyz (3), mask (1), pixel u, v (2)."""

PROPRIO_DIM = 4
"""Proprioception: gripper open, two finger joint positions, episode time in [-1, 1] (RVT)."""

GRIPPER_POSE_DIM = 12
"""With ``network.gripper_pose_input``: the gripper's rotation matrix and position (:func:`rig_pose_features`)."""


def proprio_dim(config: VIHEConfig) -> int:
    """Width of the proprioception the network reads (:meth:`VIHEPolicy.proprio_input`)."""
    return PROPRIO_DIM + (GRIPPER_POSE_DIM if config.network.gripper_pose_input else 0)


# ------------------------------------------------------------------------------ rotary encoding
class Rotary3D(nn.Module):
    """3D rotary position encoding: a third of each head's channels rotates with each of x, y, z.

    Positions are in workspace units (the workspace cube spans [-1, 1]); frequencies are
    geometric from 1 to ``max_frequency`` radians per unit.
    """

    def __init__(self, head_dim: int, max_frequency: float) -> None:
        super().__init__()
        pairs = head_dim // 6
        freqs = torch.logspace(0.0, math.log10(max_frequency), pairs) if pairs > 1 else torch.ones(1)
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, positions: Tensor) -> tuple[Tensor, Tensor]:
        """``(B, N, 3) -> cos, sin (B, 1, N, head_dim)``."""
        angles = positions.float()[..., None] * self.freqs  # (B, N, 3, pairs)
        angles = angles.flatten(-2).repeat_interleave(2, dim=-1)  # (B, N, head_dim)
        return angles.cos()[:, None], angles.sin()[:, None]


def apply_rotary(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate channel pairs (0, 1), (2, 3), ... of ``x (B, h, N, d)`` by the encoded angles."""
    pairs = x.unflatten(-1, (-1, 2))
    rotated = torch.stack((-pairs[..., 1], pairs[..., 0]), -1).flatten(-2)
    return (x * cos + rotated * sin).to(x.dtype)


# ---------------------------------------------------------------------------------- attention
@dataclass
class StageCache:
    """Keys and values of the stages computed so far, per layer: ``group -> (k, v)``, each
    ``(B, heads, N_group, head_dim)``. Groups: ``"lang"``, then stage numbers."""

    layers: list[dict] = field(default_factory=list)


def attention(q: Tensor, k: Tensor, v: Tensor, dropout_p: float) -> Tensor:
    """Unmasked softmax attention: ``q (B, h, Nq, d), k, v (B, h, Nk, d) -> (B, h, Nq, d)``.

    PyTorch's fused kernel, except in bf16 / fp16 on the CPU: there, at these few hundred
    tokens, the CPU flash kernel's backward costs 5-7x its forward, while two batched matmuls
    (AMX) and a softmax cost about half the fused kernel's forward + backward. In fp32 the fused
    kernel is the faster one on the CPU too. The two are the same function
    (``tests/policies/test_modeling.py``).
    """
    if q.device.type != "cpu" or q.dtype == torch.float32:
        return F.scaled_dot_product_attention(q, k, v, dropout_p=dropout_p)
    scores = (q * q.shape[-1] ** -0.5) @ k.transpose(-1, -2)
    # The softmax of the bf16 scores as they are (the kernel computes in fp32 and rounds once):
    # autocast would widen it to fp32 and add two casts of the (B, h, Nq, Nk) matrix each way.
    weights = torch._softmax(scores, -1, False)
    if dropout_p > 0:
        weights = F.dropout(weights, dropout_p)
    return weights @ v


class FeedForward(nn.Module):
    def __init__(self, dim: int, mult: int, kind: str, dropout: float) -> None:
        super().__init__()
        hidden = dim * mult
        self.kind = kind
        self.proj_in = nn.Linear(dim, hidden * 2 if kind == "geglu" else hidden)
        self.proj_out = nn.Linear(hidden, dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        h = self.proj_in(x)
        if self.kind == "geglu":
            a, gate = h.chunk(2, dim=-1)
            h = a * F.gelu(gate)
        else:
            h = F.gelu(h)
        return self.proj_out(self.dropout(h))


class AttentionBlock(nn.Module):
    """Pre-norm self-attention + feed-forward; attends to its own tokens plus given past keys."""

    def __init__(self, dim: int, heads: int, head_dim: int, ff_mult: int, ff_kind: str, dropout: float) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * heads * head_dim, bias=False)
        self.out = nn.Linear(heads * head_dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = FeedForward(dim, ff_mult, ff_kind, dropout)
        self.dropout = dropout

    def qkv_heads(self, x: Tensor, rope: tuple[Tensor, Tensor] | None) -> tuple[Tensor, Tensor, Tensor]:
        """``(B, N, dim) -> q, k, v (B, heads, N, head_dim)`` with RoPE applied to q and k."""
        q, k, v = self.qkv(self.norm1(x)).unflatten(-1, (3, self.heads, self.head_dim)).permute(2, 0, 3, 1, 4)
        if rope is not None:
            q, k = apply_rotary(q, *rope), apply_rotary(k, *rope)
        return q, k, v

    def finish(self, x: Tensor, attended: Tensor) -> Tensor:
        x = x + self.out(attended.transpose(1, 2).flatten(2))
        return x + self.ff(self.norm2(x))

    def forward(self, x: Tensor, rope, past_k: list[Tensor], past_v: list[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        q, k, v = self.qkv_heads(x, rope)
        keys = torch.cat([*past_k, k], dim=2) if past_k else k
        values = torch.cat([*past_v, v], dim=2) if past_v else v
        attended = attention(q, keys, values, self.dropout if self.training else 0.0)
        return self.finish(x, attended), k, v


# ------------------------------------------------------------------------------ image encoding
class PatchEmbedding(nn.Module):
    """Per-pixel stem, patchify convolution, proprioception concatenated to every patch token."""

    def __init__(
        self, stem: int, patch: int, proprio_channels: int, dim: int, proprio_dim: int = PROPRIO_DIM, kernel: int = 3
    ) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(INPUT_CHANNELS, stem, 1), nn.GELU(), nn.Conv2d(stem, stem, kernel, padding=kernel // 2), nn.GELU()
        )
        self.patchify = nn.Conv2d(stem, stem, patch, stride=patch)
        self.proprio = nn.Sequential(
            nn.Linear(proprio_dim, proprio_channels), nn.GELU(), nn.Linear(proprio_channels, proprio_channels)
        )
        self.fuse = nn.Linear(stem + proprio_channels, dim)

    def forward(self, images: Tensor, proprio: Tensor, film: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``images (B, V, C, H, W), proprio (B, P) -> tokens (B, V, T, dim), stem (B*V, stem, H, W)``;
        ``film (B, 2 * stem)``: per-scene gain and bias of the stem's channels (``network.language_film``)."""
        B, V = images.shape[:2]
        # Channels-last: oneDNN's convolutions (and their backward) at these widths are ~1.5x
        # faster on the CPU than from NCHW (``benchmarks/results/train_throughput_amx.json``).
        stem = self.stem(images.flatten(0, 1).contiguous(memory_format=torch.channels_last))
        if film is not None:
            gain, bias = film.to(stem.dtype).repeat_interleave(V, 0)[:, :, None, None].chunk(2, 1)
            stem = stem + stem * gain + bias  # not (1 + gain): in bf16 a small gain would round away
        patches = self.patches(stem).unflatten(0, (B, V))  # (B, V, T, stem)
        prop = self.proprio(proprio)[:, None, None].expand(-1, V, patches.shape[2], -1)
        return self.fuse(torch.cat((patches, prop.to(patches.dtype)), -1)), stem

    def patches(self, stem: Tensor) -> Tensor:
        """The patchify convolution (kernel = stride = p) as one matmul over the channels-last
        stem's patches, the same numbers as ``self.patchify(stem)`` for a third less time in
        forward + backward. ``(N, c, H, W) -> (N, T, c)``, tokens in row-major patch order."""
        p = self.patchify.stride[0]
        N, c, H, W = stem.shape
        pixels = stem.permute(0, 2, 3, 1)  # (N, H, W, c): a view of channels-last memory
        patches = pixels.reshape(N, H // p, p, W // p, p, c).permute(0, 1, 3, 2, 4, 5).reshape(N, -1, p * p * c)
        weight = self.patchify.weight.permute(0, 2, 3, 1).flatten(1)  # (c_out, p * p * c), (i, j, c) order
        return F.linear(patches, weight, self.patchify.bias)


class HeatmapDecoder(nn.Module):
    """Tokens back to full resolution: per-pixel heatmap logit + features for the action heads."""

    def __init__(self, dim: int, stem: int, patch: int, feature_channels: int, kernel: int = 3) -> None:
        super().__init__()
        self.patch = patch
        self.expand = nn.Linear(dim, stem * patch * patch)
        pad = kernel // 2
        # With kernel 1 the first convolution is linear per pixel in the upsampled tokens, as
        # ``expand`` is: their product is one map of ``expand``'s shape, so the convolution reads
        # only the stem and is added (no concatenation; the same function class, fewer FLOPs).
        self.stem_proj = nn.Conv2d(stem, stem, 1) if kernel == 1 else None
        first = [] if kernel == 1 else [nn.Conv2d(2 * stem, stem, kernel, padding=pad)]
        self.refine = nn.Sequential(
            *first,
            nn.GELU(),
            nn.Conv2d(stem, 1 + feature_channels, kernel, padding=pad),
        )

    def forward(self, tokens: Tensor, stem: Tensor) -> tuple[Tensor, Tensor]:
        """``tokens (B, V, T, dim), stem (B*V, c, H, W) -> logits (B, V, H, W), features (B, V, F, H, W)``."""
        B, V, T, _ = tokens.shape
        g = round(math.sqrt(T))
        x = self.expand(tokens.flatten(0, 1)).transpose(1, 2).unflatten(-1, (g, g))  # (BV, c*p*p, g, g)
        x = F.pixel_shuffle(x, self.patch)  # (BV, c, H, W)
        if self.stem_proj is None:
            x = torch.cat((x, stem.to(x.dtype)), 1).contiguous(memory_format=torch.channels_last)
        else:
            x = x.contiguous(memory_format=torch.channels_last) + self.stem_proj(stem.to(x.dtype))
        out = self.refine(x).unflatten(0, (B, V))
        return out[:, :, 0], out[:, :, 1:]


# ------------------------------------------------------------------------------------ network
class VIHENetwork(nn.Module):
    """Encoder + stage-masked transformer + heatmap decoder (the heads live in ``heads.py``)."""

    def __init__(self, config: VIHEConfig) -> None:
        super().__init__()
        net, V = config.network, 5
        self.config = config
        self.cross_stage = net.cross_stage_attention
        self.patch_embed = PatchEmbedding(
            net.stem_channels, net.patch_size, net.proprio_channels, net.dim, proprio_dim(config), net.conv_kernel
        )
        self.lang_proj = nn.Linear(config.language.embedding_dim, net.dim)
        self.lang_film = nn.Linear(config.language.embedding_dim, 2 * net.stem_channels) if net.language_film else None
        if self.lang_film is not None:  # the identity at first: a trained policy's features unchanged
            nn.init.zeros_(self.lang_film.weight)
            nn.init.zeros_(self.lang_film.bias)
        self.lang_pos = nn.Parameter(torch.randn(config.language.max_tokens, net.dim) * 0.02)
        self.view_embed = nn.Parameter(torch.randn(config.num_stages, V, net.dim) * 0.02)
        patches = (config.rig.image_size // net.patch_size) ** 2
        self.patch_pos = (
            nn.Parameter(torch.randn(config.num_stages, V, patches, net.dim) * 0.02)
            if net.uses_learned_positions
            else None
        )
        self.rotary = Rotary3D(net.head_dim, net.rotary_max_frequency) if net.rotary else None
        # Learned 3D positions of the language tokens for RoPE (they have no place in space).
        self.lang_rotary_pos = nn.Parameter(torch.zeros(config.language.max_tokens, 3)) if net.rotary else None
        self.blocks = nn.ModuleList(
            AttentionBlock(net.dim, net.heads, net.head_dim, net.ff_mult, net.feed_forward, net.dropout)
            for _ in range(net.depth)
        )
        self.rig_embed = nn.Linear(12, net.dim) if net.rig_pose_input and config.num_stages > 1 else None
        self.norm = nn.LayerNorm(net.dim)
        self.decoder = HeatmapDecoder(net.dim, net.stem_channels, net.patch_size, net.feature_channels, net.conv_kernel)

    def visible_groups(self, stage: int) -> list:
        """Cached groups the tokens of ``stage`` attend to (besides themselves)."""
        return ["lang", *range(stage)] if self.cross_stage and stage > 0 else []

    def stage_has_language(self, stage: int) -> bool:
        """Stage 0 holds the language tokens; without cross-stage attention every stage has its copy."""
        return stage == 0 or not self.cross_stage

    def forward_stage(
        self,
        stage: int,
        images: Tensor,
        patch_positions: Tensor,
        proprio: Tensor,
        cache: StageCache,
        language: Tensor | None = None,
        rig_pose: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Run one stage through the network, reading and extending ``cache``.

        Args:
            images: ``(B, V, 10, H, W)`` network input of the stage (see :func:`stage_input`).
            patch_positions: ``(B, V, T, 3)`` patch locations in workspace units (for RoPE).
            proprio: ``(B, P)`` (:func:`proprio_dim`).
            language: ``(B, L, D_lang)`` instruction tokens; required where
                :meth:`stage_has_language`, and at every stage with ``network.language_film``.
            rig_pose: ``(B, 12)`` the in-hand rig's rotation (flattened) and centre in workspace
                units (:func:`rig_pose_features`); required at stages > 0 with ``network.rig_pose_input``.

        Returns:
            ``heatmap (B, V, H, W)`` logits, ``features (B, V, F, H, W)``, ``pooled (B, dim)``.
        """
        B, V = images.shape[:2]
        film = None
        if self.lang_film is not None:
            if language is None:
                raise ValueError(f"stage {stage} needs the language tokens (network.language_film)")
            film = self.lang_film(language.mean(1).to(self.lang_film.weight.dtype))
        tokens, stem = self.patch_embed(images, proprio, film)  # (B, V, T, dim)
        T = tokens.shape[2]
        tokens = tokens + self.view_embed[stage][None, :, None].to(tokens.dtype)
        if self.patch_pos is not None:
            tokens = tokens + self.patch_pos[stage][None].to(tokens.dtype)
        if self.rig_embed is not None and stage > 0:
            if rig_pose is None:
                raise ValueError(f"stage {stage} needs its rig pose (network.rig_pose_input)")
            tokens = tokens + self.rig_embed(rig_pose.to(self.rig_embed.weight.dtype))[:, None, None].to(tokens.dtype)
        tokens = tokens.flatten(1, 2)
        positions = patch_positions.flatten(1, 2)
        n_lang = 0
        if self.stage_has_language(stage):
            if language is None:
                raise ValueError(f"stage {stage} needs the language tokens")
            lang = self.lang_proj(language) + self.lang_pos[: language.shape[1]]
            n_lang = lang.shape[1]
            tokens = torch.cat((lang.to(tokens.dtype), tokens), 1)
            if self.rotary is not None:
                lang_pos = self.lang_rotary_pos[:n_lang].to(positions.dtype).expand(B, -1, -1)
                positions = torch.cat((lang_pos, positions), 1)
        rope = self.rotary(positions) if self.rotary is not None else None
        if not cache.layers:
            cache.layers = [{} for _ in self.blocks]
        groups = self.visible_groups(stage)
        x = tokens
        for block, store in zip(self.blocks, cache.layers):
            past = [store[g] for g in groups]
            x, k, v = block(x, rope, [p[0] for p in past], [p[1] for p in past])
            if n_lang:
                store["lang"] = (k[:, :, :n_lang], v[:, :, :n_lang])
            store[stage] = (k[:, :, n_lang:], v[:, :, n_lang:])
        x = self.norm(x[:, n_lang:])
        heatmap, features = self.decoder(x.unflatten(1, (V, T)), stem)
        return {"heatmap": heatmap, "features": features, "pooled": x.amax(1)}


def rig_pose_features(T_world_rig: Tensor, center: Tensor, half_size: float) -> Tensor:
    """The rig pose as the network reads it: rotation matrix (row-major) and centre in workspace
    units. ``(B, 4, 4) -> (B, 12)``."""
    return torch.cat((T_world_rig[:, :3, :3].flatten(1), (T_world_rig[:, :3, 3] - center) / half_size), -1)


def stage_input(render_images: Tensor, mask: Tensor, T_rig_world: Tensor, half_size: Tensor, far: Tensor) -> Tensor:
    """Normalise a render into the network input ``(B, V, 10, H, W)``.

    Args:
        render_images: ``(B, V, 7, H, W)`` r g b depth x y z from the rasterizer.
        mask: ``(B, V, H, W)`` filled pixels.
        T_rig_world: ``(B, 4, 4)`` world-to-rig transforms; xyz is given in the rig frame
            divided by the stage's half size, so the in-hand stages see gripper-relative geometry.
        half_size: ``(B,)`` half side of the stage cube; far: ``(B, V)`` depth range of each view.
    """
    B, V, _, H, W = render_images.shape
    m = mask[:, :, None].to(render_images.dtype)
    rgb = render_images[:, :, 0:3] * 2 - 1
    depth = (render_images[:, :, 3:4] / far[..., None, None, None]) * 2 - 1
    xyz = render_images[:, :, 4:7]
    R, t = T_rig_world[:, None, :3, :3], T_rig_world[:, None, :3, 3]
    local = torch.einsum("bvij,bvjhw->bvihw", R.expand(B, V, 3, 3), xyz) + t[..., None, None]
    local = local / half_size[:, None, None, None, None]
    ys = torch.linspace(-1, 1, H, device=mask.device, dtype=render_images.dtype)
    xs = torch.linspace(-1, 1, W, device=mask.device, dtype=render_images.dtype)
    pix = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), 0).expand(B, V, 2, H, W)
    return torch.cat((rgb * m, depth * m, local * m, m, pix), 2)


def patch_positions(xyz: Tensor, mask: Tensor, patch: int, fallback: Tensor, center: Tensor, half: float) -> Tensor:
    """3D location of every patch in workspace units: the mean of its drawn points, or ``fallback``.

    Args:
        xyz: ``(B, V, 3, H, W)`` world xyz; mask ``(B, V, H, W)``.
        fallback: ``(B, V, T, 3)`` world points used for empty patches (patch centres at mid depth).
        center, half: workspace centre ``(3,)`` and half size mapping the workspace to [-1, 1].
    Returns ``(B, V, T, 3)``.
    """
    B, V = mask.shape[:2]
    m = mask.flatten(0, 1)[:, None].float()
    count = F.avg_pool2d(m, patch) * patch * patch  # (BV, 1, g, g)
    total = F.avg_pool2d(xyz.flatten(0, 1).float() * m, patch) * patch * patch
    mean = (total / count.clamp(min=1)).flatten(2).transpose(1, 2).unflatten(0, (B, V))  # (B, V, T, 3)
    filled = (count > 0).flatten(2).transpose(1, 2).unflatten(0, (B, V))
    world = torch.where(filled, mean, fallback.float())
    return (world - center) / half
