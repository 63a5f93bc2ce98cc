"""The visibility measure on a hand-made scene: a small box on a table under a slab (an arm)."""

from __future__ import annotations

import torch

from experiments.insertion_precision.target_visibility import object_mask, object_pixels, summarise
from vihe.policies.vihe.configuration import load_config
from vihe.rendering.rigs import Workspace

TABLE_Z = 0.75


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


def test_the_object_is_the_points_under_the_target_above_the_table():
    points, _, valid, pose, n_box = scene(with_slab=True)
    mask = object_mask(points, valid, pose[:, :3], radius=0.035, table_z=TABLE_Z)
    assert int(mask.sum()) == n_box  # not the table, not the slab above the target
    first_box = len(grid((0.0, 0.4), (-0.2, 0.2), (TABLE_Z, TABLE_Z), 0.005))
    assert bool(mask[0, first_box : first_box + n_box].all())


def test_a_slab_above_hides_the_box_from_stage_0s_top_view_and_not_from_the_in_hand_one():
    config = load_config("cpu-small")
    workspace = Workspace(tuple(config.workspace))
    names = ["top", "front", "back", "left", "right"]
    visible, filled = {}, {}
    for with_slab in (False, True):
        points, colors, valid, pose, _ = scene(with_slab)
        mask = object_mask(points, valid, pose[:, :3], radius=0.035, table_z=TABLE_Z)
        for stage in (0, 2):
            shown, alone = object_pixels(points, colors, valid, mask, config.rig, workspace, stage, pose)
            assert int(alone[0, 0]) > 0  # the box fills pixels of the top view when drawn alone
            filled[stage] = int(alone[0, 0])
            visible[with_slab, stage] = summarise(shown.numpy(), alone.numpy(), names)["top"]["visible_median"]
    assert visible[False, 0] == 1.0 and visible[False, 2] == 1.0  # nothing above it: all its pixels shown
    assert visible[True, 0] == 0.0  # the slab wins every pixel of the workspace top view
    assert visible[True, 2] == 1.0  # the in-hand rig's box ends below the slab
    assert filled[2] > 4 * filled[0]  # stage 2 sees a quarter of the workspace: 16 x the pixels, less the sprites
