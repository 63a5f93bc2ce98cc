"""Action heads: translation from heatmaps over 3D candidate points, rotation bins, gripper, collision.

Translation. The candidate points of a stage are an ``r x r x r`` grid filling its cube (in the
rig frame, unit cube ``[-1, 1]^3`` scaled by the stage's half size). Every view of the cube rig is
axis-aligned with the rig frame, so a candidate's pixel in a view depends on only two of its grid
indices, and whether the view sees it (inside-out views see half the cube) on the third. The score
of every candidate, ``mean over the views that see it of p_view(pixel)`` with ``p_view`` the
softmax of the view's heatmap, is therefore a sum of broadcast 2D tables: no per-point gather and
no ``r^3 x V`` index cache. The small per-view index tables are cached per (placement, r, image
size, device); they are identical for the fixed stage-0 views and for every in-hand pose.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn

from vihe.policies.vihe.autoregressive import AutoregressiveRotation
from vihe.rendering.rigs import cube_rig

Tensor = torch.Tensor


@functools.lru_cache(maxsize=32)
def _view_tables(placement: str, resolution: int, image_size: int, device: str) -> list[tuple]:
    """Per view: (u axis, v axis, look axis, u index (r,), v index (r,), visible along look (r,),
    sign of the u axis, sign of the v axis)."""
    grid = torch.linspace(-1 + 1 / resolution, 1 - 1 / resolution, resolution, dtype=torch.float64)
    cams = cube_rig(torch.eye(4, dtype=torch.float64)[None], 1.0, image_size, placement)
    R = cams.T_world_cam[0, :, :3, :3]  # (V, 3, 3), columns = camera axes in the rig frame
    tables = []
    for v in range(R.shape[0]):
        axes = [int(R[v, :, c].abs().argmax()) for c in range(3)]
        signs = [float(R[v, axes[c], c]) for c in range(3)]
        if sorted(axes) != [0, 1, 2] or any(abs(abs(s) - 1) > 1e-6 for s in signs):
            raise ValueError("candidate scoring needs views aligned with the rig axes")
        # Pixel of coordinate g along the camera x (y) axis: (sign * g + 1) * S / 2 - 0.5.
        u = torch.round((signs[0] * grid + 1) * image_size / 2 - 0.5).clamp(0, image_size - 1).long()
        w = torch.round((signs[1] * grid + 1) * image_size / 2 - 0.5).clamp(0, image_size - 1).long()
        origin_depth = -(cams.T_world_cam[0, v, :3, 3] @ R[v, :, 2])  # depth of the rig origin
        depth = signs[2] * grid + origin_depth
        visible = (depth >= cams.near[0, v] - 1e-9) & (depth <= cams.far[0, v] + 1e-9)
        tables.append((axes[0], axes[1], axes[2], u.to(device), w.to(device), visible.to(device), *signs[:2]))
    return tables


def candidate_grid(resolution: int, device=None) -> Tensor:
    """Unit-cube coordinates of the candidate points along one axis. ``-> (r,)``."""
    return torch.linspace(-1 + 1 / resolution, 1 - 1 / resolution, resolution, device=device)


def candidate_scores(heatmap: Tensor, placement: str, resolution: int) -> Tensor:
    """Score every candidate point. ``heatmap (B, V, S, S)`` logits -> ``(B, r, r, r)`` indexed (x, y, z).

    A candidate's score is the mean, over the views that see it, of ``S^2 * softmax(view)`` at its
    pixel (1 everywhere for a uniform heatmap); candidates no view sees score 0.
    """
    B, V, S, _ = heatmap.shape
    probs = torch.softmax(heatmap.float().flatten(2), -1).view(B, V, S, S) * (S * S)
    tables = _view_tables(placement, resolution, S, str(heatmap.device))
    total = heatmap.new_zeros((B, resolution, resolution, resolution), dtype=torch.float32)
    count = heatmap.new_zeros((resolution, resolution, resolution), dtype=torch.float32)
    for v, (au, av, al, u, w, vis, _, _) in enumerate(tables):
        table = probs[:, v][:, w][:, :, u]  # (B, r over v-axis, r over u-axis)
        shape = [B, 1, 1, 1]
        shape[1 + av], shape[1 + au] = resolution, resolution
        # Put the (v-axis, u-axis) table onto grid axes (av, au).
        table = table if av < au else table.transpose(1, 2)
        view_scores = table.reshape(shape)
        vis_shape = [1, 1, 1]
        vis_shape[al] = resolution
        visf = vis.float().view(vis_shape)
        total = total + view_scores * visf
        count = count + visf.expand(resolution, resolution, resolution)
    return total / count.clamp(min=1)


def best_candidate_index(heatmap: Tensor, placement: str, resolution: int) -> Tensor:
    """Grid indices (x, y, z) of the best candidate per scene. ``(B, V, S, S) -> (B, 3)`` int64."""
    scores = candidate_scores(heatmap, placement, resolution)
    flat = scores.view(scores.shape[0], -1).argmax(-1)
    r = resolution
    return torch.stack((flat // (r * r), (flat // r) % r, flat % r), -1)


def best_candidate(heatmap: Tensor, placement: str, resolution: int) -> Tensor:
    """Unit-cube coordinates of the best candidate per scene. ``(B, V, S, S) -> (B, 3)``."""
    return candidate_grid(resolution, heatmap.device)[best_candidate_index(heatmap, placement, resolution)]


def refine_candidate(heatmap: Tensor, placement: str, resolution: int, idx: Tensor, window: int = 2) -> Tensor:
    """Sub-pixel position around the best candidate: in every view that sees ``unit`` the
    expected pixel of the view's softmax over a ``(2 window + 1)^2`` patch around the candidate's
    pixel, turned back into the two rig-frame coordinates the view measures and averaged, per
    axis, over the views that measure it. The argmax alone is only as fine as the candidate grid
    (a pixel: 5 mm at ``cpu-small``'s stage 2). ``heatmap (B, V, S, S)``, ``idx (B, 3)`` the candidate's
    grid indices (:func:`best_candidate_index`) ``->`` unit-cube coordinates ``(B, 3)``."""
    B, V, S, _ = heatmap.shape
    probs = torch.softmax(heatmap.float().flatten(2), -1).view(B, V, S, S)
    unit = candidate_grid(resolution, heatmap.device)[idx]
    offsets = torch.arange(-window, window + 1, device=heatmap.device)
    total = torch.zeros(B, 3, device=heatmap.device)
    count = torch.zeros(B, 3, device=heatmap.device)
    rows = torch.arange(B, device=heatmap.device)
    for v, (au, av, al, u, w, vis, su, sv) in enumerate(_view_tables(placement, resolution, S, str(heatmap.device))):
        pu, pw = u[idx[:, au]], w[idx[:, av]]  # (B,) the candidate's pixel: column, row
        cols = (pu[:, None] + offsets).clamp(0, S - 1)  # (B, K)
        lines = (pw[:, None] + offsets).clamp(0, S - 1)
        patch = probs[rows[:, None, None], v, lines[:, :, None], cols[:, None, :]]  # (B, K, K)
        inside = ((pu[:, None] + offsets >= 0) & (pu[:, None] + offsets < S)).float()
        inside_w = ((pw[:, None] + offsets >= 0) & (pw[:, None] + offsets < S)).float()
        patch = patch * inside_w[:, :, None] * inside[:, None, :]
        mass = patch.sum((1, 2)).clamp(min=1e-12)
        mean_u = (patch.sum(1) * cols.float()).sum(-1) / mass
        mean_w = (patch.sum(2) * lines.float()).sum(-1) / mass
        seen = vis[idx[:, al]].float()  # the views that see the candidate
        for axis, pixel, sign in ((au, mean_u, su), (av, mean_w, sv)):
            total[:, axis] += seen * sign * ((pixel + 0.5) * 2 / S - 1)
            count[:, axis] += seen
    refined = torch.where(count > 0, total / count.clamp(min=1), unit)
    return refined.clamp(-1, 1)


def heatmap_targets(uv: Tensor, size: int, sigma: float, truncate: float) -> Tensor:
    """Truncated Gaussian targets around continuous pixels. ``uv (B, V, 2) -> (B, V, S*S)``, rows sum to 1."""
    coords = torch.arange(size, device=uv.device, dtype=torch.float32)
    du = coords[None, None, :] - uv[..., 0:1].float()  # (B, V, S) over columns
    dv = coords[None, None, :] - uv[..., 1:2].float()  # over rows
    g = torch.exp(-(dv[..., :, None] ** 2 + du[..., None, :] ** 2) / (2 * sigma**2))  # (B, V, S, S)
    g = torch.where(g >= truncate, g, torch.zeros_like(g)).flatten(2)
    return g / g.sum(-1, keepdim=True).clamp(min=1e-12)


def location_weights(cameras, position: Tensor, sigma: float, truncate: float) -> Tensor:
    """Per-view pooling weights around one 3D point per scene: the translation target's truncated
    Gaussian at its projection, zero in the views that do not see it (RVT-2 pools the rotation
    features at a location: the ground truth in training, the prediction when acting).
    ``position (B, 3)`` world ``-> (B, V, H*W)``."""
    uv, depth = cameras.project(position[:, None].float())
    seen = cameras.in_view(uv, depth)[..., 0]  # (B, V)
    return heatmap_targets(uv[:, :, 0], cameras.image_size, sigma, truncate) * seen[..., None].float()


def heatmap_loss(heatmap: Tensor, target: Tensor, visible: Tensor) -> Tensor:
    """Cross-entropy per view against soft targets, mean over visible views. ``-> (B,)``."""
    logp = torch.log_softmax(heatmap.float().flatten(2), -1)
    ce = -(target * logp).sum(-1)  # (B, V)
    vis = visible.float()
    return (ce * vis).sum(-1) / vis.sum(-1).clamp(min=1)


class RunningStandardize(nn.Module):
    """``(x - mean) / std`` per feature with running statistics in training and acting alike
    (momentum ``momentum`` per training batch, no gradient through them; a batch-norm whose
    training step does not depend on the other samples of a small batch). ``(B, D) -> (B, D)``."""

    def __init__(self, width: int, momentum: float = 0.05, eps: float = 1e-6) -> None:
        super().__init__()
        self.momentum, self.eps = momentum, eps
        self.register_buffer("mean", torch.zeros(width))
        self.register_buffer("var", torch.ones(width))
        self.register_buffer("batches", torch.zeros((), dtype=torch.long))

    def forward(self, x: Tensor) -> Tensor:
        if self.training:
            with torch.no_grad():
                # The first batches set the statistics outright (an average over them), later
                # ones move them by ``momentum``.
                rate = max(self.momentum, 1.0 / float(self.batches + 1))
                self.mean.lerp_(x.mean(0), rate)
                self.var.lerp_(x.var(0, unbiased=False), rate)
                self.batches += 1
        return (x - self.mean) * torch.rsqrt(self.var + self.eps)


class LayoutReader(nn.Module):
    """Reads the decoder features of every view with their spatial layout kept (``network.rotation_reader=conv``):
    one small CNN shared by the views (three strided convolutions, ``F -> 32 -> 64 -> 64`` channels,
    each halving the side), flattened, the views concatenated, then a linear layer and a GELU.
    Max and heatmap pooling keep only a multiset of feature values per view, so an in-plane turn
    of the object in a view barely moves them; the flattened map keeps where each feature is.
    With ``pool="average"`` (``network.rotation_reader_pool``) each view's map is averaged over its
    positions instead of flattened: where in the view (or window) the object lies matters much less
    than what the CNN sees around each pixel (its last layer sees 17 pixels; the strides and the
    zero padding keep it from exact invariance to a shift of a pixel or two).
    ``features (B, V, F, S, S) -> (B, hidden)``; channels-last features are fine."""

    def __init__(self, views: int, feature_channels: int, image_size: int, hidden: int, pool: str = "flatten") -> None:
        super().__init__()
        if pool not in ("flatten", "average"):
            raise ValueError(f"LayoutReader pool: expected flatten or average, got {pool!r}")
        self.pool = pool
        self.cnn = nn.Sequential(
            nn.Conv2d(feature_channels, 32, 5, stride=2, padding=2),
            nn.GELU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(64, 64, 3, stride=2, padding=1),
            nn.GELU(),
        )
        side = image_size
        for _ in range(3):  # each convolution above maps a side s to ceil(s / 2)
            side = (side + 1) // 2
        cells = 1 if pool == "average" else side * side
        self.project = nn.Sequential(nn.Linear(views * 64 * cells, hidden), nn.GELU())

    def forward(self, features: Tensor) -> Tensor:
        B = features.shape[0]
        maps = self.cnn(features.flatten(0, 1))  # (B V, 64, ceil(S/8), ceil(S/8))
        if self.pool == "average":
            maps = maps.mean((2, 3))  # (B V, 64)
        return self.project(maps.reshape(B, -1))


def crop_windows(images: Tensor, uv: Tensor, seen: Tensor, size: int) -> Tensor:
    """Each view's ``size``-pixel window centred on the pixel nearest ``uv`` (zeros beyond the
    image, and the whole window zero in views where ``seen`` is False); differentiable in
    ``images``. ``images (B, V, C, S, S)``, ``uv (B, V, 2)`` continuous (column, row),
    ``seen (B, V)`` bool ``-> (B, V, C, size, size)``."""
    B, V, _, S, _ = images.shape
    centre = uv.round().long().clamp(-size, S + size)  # far off the image: an all-zero window
    offsets = torch.arange(size, device=images.device) - size // 2
    cols, rows = centre[..., 0:1] + offsets, centre[..., 1:2] + offsets  # (B, V, size)
    inside = ((rows >= 0) & (rows < S))[..., :, None] & ((cols >= 0) & (cols < S))[..., None, :]
    b = torch.arange(B, device=images.device)[:, None, None, None]
    v = torch.arange(V, device=images.device)[None, :, None, None]
    pixels = images.permute(0, 1, 3, 4, 2)  # (B, V, S, S, C)
    window = pixels[b, v, rows.clamp(0, S - 1)[..., :, None], cols.clamp(0, S - 1)[..., None, :]]
    keep = (inside & seen[..., None, None]).to(images.dtype)[..., None]
    return (window * keep).permute(0, 1, 4, 2, 3)


class ActionHead(nn.Module):
    """Rotation (3 x n_bins), gripper open (2) and collision (2) logits of one stage.

    Inputs are the decoder features weighted by each view's translation heatmap (softmax) and
    max-pooled, per view, plus the max-pooled transformer tokens. With ``detach_weights`` (RVT,
    VIHE) the heatmap is only a weighting here: the rotation and gripper losses do not pull the
    translation logits towards wherever their features happen to be useful. Explicit ``weights``
    (:func:`location_weights`, ``action.rotation_feature_weights=location``) replace the heatmap's.
    With ``residual_rotation`` (a relative stage under ``action.refinement_rotation_head=continuous``)
    a linear layer on the MLP's last hidden layer also gives a 6D rotation
    (:func:`~vihe.geometry.se3.rotation_6d_to_matrix`): the correction to the stage's reference,
    zero weights and the identity's bias so a new head starts at "no correction".
    With ``rotation_head="autoregressive"`` (``action.rotation_head``) the MLP's last layer gives
    only the x rotation logits (and open, collision) and
    :class:`~vihe.policies.vihe.autoregressive.AutoregressiveRotation` the y and z logits from its
    last hidden layer and the classes of the axes before.
    With ``rotation_reader="conv"`` (``network.rotation_reader``) a :class:`LayoutReader` of the
    features (it needs ``image_size``) adds ``hidden`` inputs to the MLP, after the pooled inputs
    (and after ``input_norm``, which standardises the pooled inputs only); with ``"window"`` the
    reader reads ``window_channels``-channel windows of ``window_size`` pixels instead
    (:func:`crop_windows`, given to :meth:`forward`), and a ``residual_rotation`` reads the
    windows' reading alone. With ``render_rotation_channels`` > 0 (an in-hand stage under
    ``network.in_hand_rotation_from_renders``) the rotation logits come from a head of their own:
    a :class:`LayoutReader` of the windows' first ``render_rotation_channels`` channels (the
    rendered inputs) and an MLP; the shared MLP gives open and collision only.
    """

    def __init__(
        self,
        views: int,
        feature_channels: int,
        dim: int,
        hidden: int,
        n_bins: int,
        detach_weights: bool = True,
        input_norm: str = "none",
        residual_rotation: bool = False,
        rotation_head: str = "independent",
        rotation_reader: str = "pooled",
        image_size: int | None = None,
        window_size: int = 24,
        window_channels: int = 0,
        render_rotation_channels: int = 0,
        reader_pool: str = "flatten",
    ) -> None:
        super().__init__()
        self.n_bins = n_bins
        self.detach_weights = detach_weights
        width = views * 2 * feature_channels + dim
        # ``network.head_input_norm``: every pooled input at unit scale, over the batch (``batch``)
        # or over the recent batches (``running``: the same statistics in training and acting).
        self.input_norm: nn.Module | None = None
        if input_norm == "batch":
            self.input_norm = nn.BatchNorm1d(width)
        elif input_norm == "running":
            self.input_norm = RunningStandardize(width)
        self.reader: LayoutReader | None = None
        if rotation_reader == "conv":
            if image_size is None:
                raise ValueError("the conv rotation reader needs the image size")
            self.reader = LayoutReader(views, feature_channels, image_size, hidden, reader_pool)
        elif rotation_reader == "window":
            self.reader = LayoutReader(views, window_channels, window_size, hidden, reader_pool)
        self.reads_window = rotation_reader == "window"
        autoregressive = rotation_head == "autoregressive"
        self.mlp = nn.Sequential(
            nn.Linear(width + (hidden if self.reader is not None else 0), hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, (1 if autoregressive else 3) * n_bins + 4),
        )
        self.residual_rotation: nn.Linear | None = None
        if residual_rotation:
            self.residual_rotation = nn.Linear(hidden, 6)
            nn.init.zeros_(self.residual_rotation.weight)
            with torch.no_grad():
                self.residual_rotation.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]))
        self.conditioned_rotation = AutoregressiveRotation(hidden, n_bins) if autoregressive else None
        self.render_rotation_channels = render_rotation_channels
        self.render_rotation: nn.Sequential | None = None
        if render_rotation_channels:
            if not self.reads_window or autoregressive or residual_rotation:
                raise ValueError("rotation from the renders needs the window reader and the independent class head")
            self.render_rotation = nn.Sequential(
                LayoutReader(views, render_rotation_channels, window_size, hidden, reader_pool),
                nn.Linear(hidden, hidden),
                nn.GELU(),
                nn.Linear(hidden, 3 * n_bins),
            )

    def forward(
        self,
        heatmap: Tensor,
        features: Tensor,
        pooled: Tensor,
        weights: Tensor | None = None,
        rotation_condition: Tensor | None = None,
        window: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """``heatmap (B, V, H, W), features (B, V, F, H, W), pooled (B, dim)``; ``weights (B, V, H*W)``
        (each view's rows sum to 1, or 0 where the view does not see the location) or None;
        ``rotation_condition (B, 2)`` int64: the x and y classes the autoregressive head's y and z
        logits are conditioned on (training), None: the argmax of the axes before (acting; the
        independent head ignores it). ``-> {"rotation": (B, 3, n_bins), "open": (B, 2), "collision": (B, 2)}``
        plus ``rotation_6d (B, 6)`` with ``residual_rotation``. ``window (B, V, C, w, w)``: what the
        ``window`` reader reads (:func:`crop_windows`), required with it."""
        x = self.pooled_inputs(heatmap, features, pooled, weights)
        if self.input_norm is not None:
            x = self.input_norm(x.float()).to(x.dtype)
        if self.reader is not None:
            if self.reads_window and window is None:
                raise ValueError("the window rotation reader needs its windows")
            read = self.reader(window.to(features.dtype) if self.reads_window else features)
            x = torch.cat((x, read.to(x.dtype)), -1)
        nb = self.n_bins
        residual = None
        if self.residual_rotation is None and self.conditioned_rotation is None:
            out = self.mlp(x).float()
        else:
            hidden = self.mlp[:-1](x)
            out = self.mlp[-1](hidden).float()
            if self.residual_rotation is not None:
                # With windows, the correction is read from them alone (as a plain CNN on the
                # windows reads a rig's turn, ``experiments/rotation_probe``), not through the MLP
                # the classes and the gripper share.
                residual = self.residual_rotation(read if self.reads_window else hidden).float()
        if self.conditioned_rotation is not None:
            logits = {
                "rotation": self.conditioned_rotation(hidden, out[:, :nb], rotation_condition),
                "open": out[:, nb : nb + 2],
                "collision": out[:, nb + 2 :],
            }
        else:
            logits = {
                "rotation": out[:, : 3 * nb].view(-1, 3, nb),
                "open": out[:, 3 * nb : 3 * nb + 2],
                "collision": out[:, 3 * nb + 2 :],
            }
        if self.render_rotation is not None:  # the renders alone decide the rotation (class docstring)
            renders = window[:, :, : self.render_rotation_channels].to(features.dtype)
            logits["rotation"] = self.render_rotation(renders).float().view(-1, 3, nb)
        if residual is not None:
            logits["rotation_6d"] = residual
        return logits

    def pooled_inputs(self, heatmap: Tensor, features: Tensor, pooled: Tensor, weights: Tensor | None = None) -> Tensor:
        """What the MLP reads (arguments as :meth:`forward`): per view the weighted and the
        max-pooled features, then ``pooled``. ``-> (B, V * 2 F + dim)``."""
        if weights is None:
            heatmap = heatmap.detach() if self.detach_weights else heatmap
            weights = torch.softmax(heatmap.float().flatten(2), -1)  # (B, V, HW)
        weights = weights.to(features.dtype)
        # Pixels x channels: a plain view of the decoder's channels-last output, so neither the
        # weighting nor the max copies the (B, V, F, HW) features; ``max`` (one index per
        # channel) rather than ``amax`` (a full-size tie mask) keeps the backward small.
        feats = features.flatten(3).transpose(-1, -2)  # (B, V, HW, F)
        weighted = (weights[..., None, :] @ feats).squeeze(-2)  # (B, V, F)
        maxed = feats.max(-2).values
        return torch.cat((weighted.flatten(1), maxed.flatten(1), pooled.to(features.dtype)), -1)


def classification_losses(
    logits: dict[str, Tensor], rot_bins: Tensor, open_: Tensor, collision: Tensor, rot_soft: Tensor | None = None
) -> dict[str, Tensor]:
    """Per-sample CE: rotation summed over the 3 axes (against the classes ``rot_bins (B, 3)``, or
    the soft targets ``rot_soft (B, 3, n_bins)`` when given), gripper open, collision. Each ``(B,)``."""
    nb = logits["rotation"].shape[-1]
    if rot_soft is not None:
        rot = -(rot_soft * torch.log_softmax(logits["rotation"].float(), -1)).sum((-1, -2))
    else:
        rot = (
            F.cross_entropy(logits["rotation"].reshape(-1, nb), rot_bins.reshape(-1), reduction="none")
            .view(-1, 3)
            .sum(-1)
        )
    return {
        "rotation": rot,
        "open": F.cross_entropy(logits["open"], open_.long(), reduction="none"),
        "collision": F.cross_entropy(logits["collision"], collision.long(), reduction="none"),
    }
