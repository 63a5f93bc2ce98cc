import pytest
import torch

from vihe.errors import ConfigError
from vihe.geometry.se3 import quat_normalize
from vihe.rendering.rigs import (
    VIEW_NAMES,
    RigConfig,
    Workspace,
    in_hand_rig,
    stage_half_size,
    stage_rig,
    view_rotations,
    workspace_rig,
)

WS = Workspace()


def test_view_rotations_are_proper_and_look_inwards():
    R = view_rotations()
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3).expand(5, 3, 3))
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(5))
    cams = workspace_rig(WS, 16)
    center = torch.tensor(WS.center)
    for v, name in enumerate(VIEW_NAMES):
        origin, look = cams.T_world_cam[0, v, :3, 3], cams.T_world_cam[0, v, :3, 2]
        torch.testing.assert_close(origin + look * WS.half_size, center)
    assert cams.T_world_cam[0, 0, 2, 3] == pytest.approx(1.6)  # top camera on the top face


def test_stage_sizes_and_zoom():
    assert stage_half_size(WS, 0) == pytest.approx(0.5)
    assert stage_half_size(WS, 1) == pytest.approx(0.25)
    assert stage_half_size(WS, 2) == pytest.approx(0.125)
    assert stage_half_size(WS, 2, zoom=1.0) == pytest.approx(0.5)
    with pytest.raises(ConfigError):
        stage_half_size(WS, 1, zoom=0.5)


def test_in_hand_rig_follows_the_gripper():
    pose = torch.cat((torch.tensor([[0.1, 0.2, 1.0]]), quat_normalize(torch.tensor([[0.3, 0.1, -0.4, 0.8]]))), -1)
    inside = in_hand_rig(pose, WS, 1, 32)
    torch.testing.assert_close(inside.T_world_cam[0, :, :3, 3], pose[:, :3].expand(5, 3))
    torch.testing.assert_close(inside.far, torch.full((1, 5), 0.25))
    outside = in_hand_rig(pose, WS, 2, 32, placement="outside_in")
    torch.testing.assert_close(outside.far, torch.full((1, 5), 0.25))
    dist = (outside.T_world_cam[0, :, :3, 3] - pose[:, :3]).norm(dim=-1)
    torch.testing.assert_close(dist, torch.full((5,), 0.125))
    fixed = in_hand_rig(pose, WS, 1, 32, rotate_with_gripper=False)
    torch.testing.assert_close(fixed.T_world_cam[0, :, :3, :3], view_rotations())
    rotated = inside.T_world_cam[0, :, :3, :3]
    assert not torch.allclose(rotated, view_rotations(), atol=1e-3)


def test_stage_rig_and_errors():
    cfg = RigConfig(image_size=20)
    assert stage_rig(WS, cfg, 0, batch_size=3).batch_size == 3
    with pytest.raises(ValueError, match="pose"):
        stage_rig(WS, cfg, 1)
    with pytest.raises(ConfigError, match="placement"):
        in_hand_rig(torch.tensor([[0, 0, 1, 0, 0, 0, 1.0]]), WS, 1, 8, placement="sideways")
    with pytest.raises(ConfigError, match="bounds"):
        Workspace((0, 0, 0, 1, 1))


def test_rig_config_validates():
    with pytest.raises(ConfigError, match="zoom"):
        RigConfig(zoom=0.5)
    with pytest.raises(ConfigError, match="image_size"):
        RigConfig(image_size=0)
    with pytest.raises(ConfigError, match="splat_radius"):
        RigConfig(splat_radius=-1)
