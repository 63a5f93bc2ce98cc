"""The visibility measure on a hand-made scene: a small box on a table under a slab (an arm)."""

from __future__ import annotations

import torch

from experiments.insertion_precision.target_visibility import object_mask, object_pixels, summarise
from vihe.policies.vihe.configuration import load_config
from vihe.rendering.rigs import Workspace

TABLE_Z = 0.75
NAMES = ["top", "front", "back", "left", "right"]


def grid(x: tuple[float, float], y: tuple[float, float], z: tuple[float, float], step: float) -> torch.Tensor:
    axes = [torch.arange(lo, hi + 1e-9, step) for lo, hi in (x, y, z)]
    return torch.cartesian_prod(*axes)


def scene(with_slab: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """Table, a 4 x 3 x 2.4 cm box at (0.2, 0) and optionally a slab 45 cm above it; a target 5 cm
    above the box, fingers down. -> points, colours, valid ``(1, N, ...)``, pose ``(1, 7)``, box points."""
    table = grid((0.0, 0.4), (-0.2, 0.2), (TABLE_Z, TABLE_Z), 0.005)
    box = grid((0.18, 0.22), (-0.015, 0.015), (TABLE_Z + 0.006, TABLE_Z + 0.024), 0.003)
    parts = [table, box]
    if with_slab:
        parts.append(grid((0.1, 0.3), (-0.1, 0.1), (1.2, 1.2), 0.004))
    points = torch.cat(parts)[None].float()
    colors = torch.full_like(points, 0.5)
    valid = torch.ones(points.shape[:2], dtype=torch.bool)
    pose = torch.tensor([[0.2, 0.0, TABLE_Z + 0.075, 1.0, 0.0, 0.0, 0.0]])  # xyzw: 180 degrees about x
    return points, colors, valid, pose, len(box)


def counts(stage: int, *scenes) -> dict[str, torch.Tensor]:
    """:func:`object_pixels` of ``scenes`` batched (padded to one cloud size)."""
    config = load_config("cpu-small")
    n = max(s[0].shape[1] for s in scenes)
    pad = lambda t, value: torch.cat([t, t.new_full((1, n - t.shape[1], *t.shape[2:]), value)], 1)
    points = torch.cat([pad(s[0], 0.0) for s in scenes])
    colors = torch.cat([pad(s[1], 0.0) for s in scenes])
    valid = torch.cat([pad(s[2], False) for s in scenes])
    pose = torch.cat([s[3] for s in scenes])
    mask = object_mask(points, valid, pose[:, :3], radius=0.035, table_z=TABLE_Z)
    workspace = Workspace(tuple(config.workspace))
    return object_pixels(points, colors, valid, mask, config.rig, workspace, stage, pose, TABLE_Z)


def test_the_object_is_the_points_under_the_target_above_the_table():
    points, _, valid, pose, n_box = scene(with_slab=True)
    mask = object_mask(points, valid, pose[:, :3], radius=0.035, table_z=TABLE_Z)
    assert int(mask.sum()) == n_box  # not the table, not the slab above the target
    first_box = len(grid((0.0, 0.4), (-0.2, 0.2), (TABLE_Z, TABLE_Z), 0.005))
    assert bool(mask[0, first_box : first_box + n_box].all())


def test_a_slab_above_hides_the_box_from_stage_0s_top_view_and_not_from_the_in_hand_one():
    visible, filled = {}, {}
    for with_slab in (False, True):
        for stage in (0, 2):
            c = counts(stage, scene(with_slab))
            assert int(c["alone"][0, 0]) > 0  # the box fills pixels of the top view when drawn alone
            filled[stage] = int(c["alone"][0, 0])
            visible[with_slab, stage] = summarise({k: v.numpy() for k, v in c.items()}, NAMES)["top"]["visible_median"]
            if with_slab and stage == 0:  # every top-view pixel lost, and to the slab above
                assert int(c["shown"][0, 0]) == 0 and int(c["lost_to_above"][0, 0]) == int(c["alone"][0, 0])
    assert visible[False, 0] == 1.0 and visible[False, 2] == 1.0  # nothing above it: all its pixels shown
    assert visible[True, 0] == 0.0  # the slab wins every pixel of the workspace top view
    assert visible[True, 2] == 1.0  # the in-hand rig's box ends below the slab
    assert filled[2] > 4 * filled[0]  # stage 2 sees a quarter of the workspace: 16 x the pixels, less the sprites


def test_side_views_lose_the_box_to_the_table_in_front_of_it_and_each_loss_is_counted_once():
    c = counts(0, scene(with_slab=False))
    front = NAMES.index("front")
    lost = int(c["alone"][0, front] - c["shown"][0, front])
    assert lost > 0  # at 2 cm a pixel, the table's sprites in front cover the box's lowest rows
    assert int(c["lost_to_table"][0, front]) == lost
    assert int(c["lost_to_above"][0, front]) == 0 and int(c["lost_to_other"][0, front]) == 0
    parts = c["lost_to_table"] + c["lost_to_above"] + c["lost_to_other"]
    assert torch.equal(parts, c["alone"] - c["shown"])


def test_scenes_batched_with_padding_count_as_they_do_alone():
    covered, bare = scene(with_slab=True), scene(with_slab=False)
    assert covered[0].shape[1] != bare[0].shape[1]  # so the smaller is padded
    for stage in (0, 1, 2):
        together = counts(stage, covered, bare)
        for i, one in enumerate((covered, bare)):
            alone = counts(stage, one)
            for kind, value in alone.items():
                assert torch.equal(together[kind][i], value[0]), (stage, i, kind)
