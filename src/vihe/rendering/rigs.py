"""Camera rigs: the 5-camera cube rig over the workspace and the virtual in-hand rig.

A rig is five orthographic cameras fixed to a *rig frame* ``T_world_rig`` and a cube of half side
``s`` around its origin. In the rig frame the five views are

========  =====================  ==============  ================
view      camera on side         looks along     image up
========  =====================  ==============  ================
top       +z                     -z              +x
front     +x                     -x              +z
back      -x                     +x              +z
left      +y                     -y              +z
right     -y                     +y              +z
========  =====================  ==============  ================

Two placements:

* ``outside_in``: each camera sits on its face of the cube and looks through the whole cube
  (depth ``0 .. 2 s``). Stage 0 uses it over the workspace cube (RVT's rig).
* ``inside_out``: each camera sits at the rig origin and sees the half-cube in front of it
  (depth ``0 .. s``): an eye in the hand. The in-hand stages use it by default.

Stage ``i >= 1`` attaches the rig to a gripper pose with ``s = workspace_half / zoom**i``. With
``rotate_with_gripper`` the rig turns with the gripper, otherwise it keeps the world axes. The
gripper frame has z along the fingers (the approach direction), so a rig in that frame would have
its "top" view look back at the wrist and no view down the approach. ``in_hand_frame="approach"``
(default; the authors' code flips the gripper's z likewise) turns the rig by 180 degrees about the
gripper's x axis: the top view then looks along the approach onto what the fingers will grasp,
with its image up along the gripper's x. ``"gripper"`` keeps the unturned frame (the old rig).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import torch

from vihe.errors import ConfigError, ShapeError
from vihe.geometry.cameras import OrthographicCameras
from vihe.geometry.se3 import as_tensor, make_transform, pose_to_matrix

Tensor = torch.Tensor
Placement = Literal["outside_in", "inside_out"]

VIEW_NAMES = ("top", "front", "back", "left", "right")

# (looking direction, image-up direction) of each view in the rig frame.
_VIEW_AXES = {
    "top": ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0)),
    "front": ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "back": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "left": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    "right": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
}


def view_rotations(names: tuple[str, ...] = VIEW_NAMES, dtype=torch.float32, device=None) -> Tensor:
    """Camera orientations in the rig frame, columns = camera x, y, z. ``-> (V, 3, 3)``.

    Cached per device: building them from Python numbers on a GPU would be a host-to-device copy,
    and the render path must not synchronise with the host.
    """
    return _view_rotations(tuple(names), dtype, str(torch.device(device) if device is not None else "cpu"))


@functools.lru_cache(maxsize=64)
def _view_rotations(names: tuple[str, ...], dtype: torch.dtype, device: str) -> Tensor:
    mats = []
    for name in names:
        if name not in _VIEW_AXES:
            raise ConfigError(f"view: unknown view {name!r}; expected one of {', '.join(VIEW_NAMES)}")
        look, up = (torch.tensor(a, dtype=torch.float64) for a in _VIEW_AXES[name])
        y = -up  # image rows grow downwards
        x = torch.linalg.cross(y, look)
        mats.append(torch.stack((x, y, look), dim=-1))
    return torch.stack(mats).to(dtype=dtype, device=device)


@dataclass(frozen=True)
class Workspace:
    """The cubic workspace: bounds ``[x_min, y_min, z_min, x_max, y_max, z_max]`` in metres."""

    bounds: tuple[float, float, float, float, float, float] = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)

    def __post_init__(self) -> None:
        if len(self.bounds) != 6:
            raise ConfigError(f"workspace bounds: expected 6 numbers, got {len(self.bounds)}")
        lo, hi = self.bounds[:3], self.bounds[3:]
        if any(h <= l for l, h in zip(lo, hi)):
            raise ConfigError(f"workspace bounds: every max must exceed its min, got {self.bounds}")

    @property
    def center(self) -> tuple[float, float, float]:
        return tuple((l + h) / 2 for l, h in zip(self.bounds[:3], self.bounds[3:]))

    @property
    def half_size(self) -> float:
        """Half the side of the cube that holds the bounds (their largest half-extent)."""
        return max((h - l) / 2 for l, h in zip(self.bounds[:3], self.bounds[3:]))


def cube_rig(
    T_world_rig: Tensor,
    half_size: Tensor | float,
    image_size: int,
    placement: Placement = "outside_in",
    names: tuple[str, ...] = VIEW_NAMES,
) -> OrthographicCameras:
    """Five cameras around (``outside_in``) or at (``inside_out``) the origin of each rig frame.

    Args:
        T_world_rig: ``(B, 4, 4)`` rig frames.
        half_size: ``(B,)`` or a float: half the side of the cube each rig covers (metres).
        image_size: pixels per side.
        placement: ``"outside_in"`` or ``"inside_out"`` (see the module docstring).
    """
    T_world_rig = as_tensor(T_world_rig)
    if T_world_rig.dim() != 3 or T_world_rig.shape[-2:] != (4, 4):
        raise ShapeError(f"T_world_rig: expected (B, 4, 4), got {tuple(T_world_rig.shape)}")
    B, V = T_world_rig.shape[0], len(names)
    dtype, device = T_world_rig.dtype, T_world_rig.device
    if isinstance(half_size, torch.Tensor):
        s = half_size.to(dtype=dtype, device=device).expand(B)
    else:  # a fill, not a host-to-device copy
        s = torch.full((B,), float(half_size), dtype=dtype, device=device)
    R_rig_cam = view_rotations(names, dtype, device)  # (V, 3, 3)
    look = R_rig_cam[:, :, 2]  # (V, 3)
    if placement == "outside_in":
        origin = -look[None] * s[:, None, None]  # on the face opposite to the looking direction
        near, far = torch.zeros(B, V, dtype=dtype, device=device), (2 * s)[:, None].expand(B, V)
    elif placement == "inside_out":
        origin = torch.zeros(B, V, 3, dtype=dtype, device=device)
        near, far = torch.zeros(B, V, dtype=dtype, device=device), s[:, None].expand(B, V)
    else:
        raise ConfigError(f"placement: expected 'outside_in' or 'inside_out', got {placement!r}")
    T_rig_cam = make_transform(R_rig_cam.expand(B, V, 3, 3), origin)
    return OrthographicCameras(
        T_world_cam=T_world_rig[:, None] @ T_rig_cam,
        half_extent=s[:, None].expand(B, V).contiguous(),
        near=near.contiguous(),
        far=far.contiguous(),
        image_size=image_size,
        names=names,
    )


def workspace_rig(workspace: Workspace, image_size: int, batch_size: int = 1, device=None) -> OrthographicCameras:
    """Stage 0: the outside-in cube rig over the whole workspace, world-aligned."""
    T = _workspace_frame(workspace, str(torch.device(device) if device is not None else "cpu"))
    return cube_rig(T.expand(batch_size, 4, 4), workspace.half_size, image_size, "outside_in")


@functools.lru_cache(maxsize=64)
def _workspace_frame(workspace: Workspace, device: str) -> Tensor:
    center = torch.tensor(workspace.center, dtype=torch.float32)
    return make_transform(torch.eye(3), center)[None].to(device)


def stage_half_size(workspace: Workspace, stage: int, zoom: float = 2.0) -> float:
    """Half side of the cube seen at ``stage``: ``workspace_half / zoom**stage``."""
    if stage < 0:
        raise ValueError(f"stage: expected >= 0, got {stage}")
    if zoom < 1.0:
        raise ConfigError(f"zoom: expected >= 1 (1 = no zoom), got {zoom}")
    return workspace.half_size / zoom**stage


InHandFrame = Literal["approach", "gripper"]


@functools.lru_cache(maxsize=16)
def _flip_about_x(dtype: torch.dtype, device: str) -> Tensor:
    return torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=dtype)).to(device)


def in_hand_frame(pose: Tensor, rotate_with_gripper: bool = True, frame: InHandFrame = "approach") -> Tensor:
    """The in-hand rig frame ``T_world_rig (B, 4, 4)`` at gripper poses ``(B, 7)`` (see the module
    docstring): at the gripper position, turned with the gripper (``approach``: and by 180 degrees
    about its x axis) or world-aligned."""
    T = pose_to_matrix(pose)
    if not rotate_with_gripper:
        return make_transform(torch.eye(3, dtype=T.dtype, device=T.device).expand_as(T[:, :3, :3]), T[:, :3, 3])
    if frame == "approach":
        return make_transform(T[:, :3, :3] @ _flip_about_x(T.dtype, str(T.device)), T[:, :3, 3])
    if frame != "gripper":
        raise ConfigError(f"in-hand frame: expected 'approach' or 'gripper', got {frame!r}")
    return T


def in_hand_rig(
    pose: Tensor,
    workspace: Workspace,
    stage: int,
    image_size: int,
    *,
    zoom: float = 2.0,
    rotate_with_gripper: bool = True,
    placement: Placement = "inside_out",
    frame: InHandFrame = "approach",
) -> OrthographicCameras:
    """The virtual in-hand rig of ``stage`` attached to gripper poses.

    Args:
        pose: ``(B, 7)`` gripper poses ``[x, y, z, qx, qy, qz, qw]`` in the world frame.
        workspace: sets the cube size of stage 0 that the stages zoom into.
        stage: 1 or 2 (0 gives a rig of the full workspace size at the pose).
        zoom: field-of-view shrink per stage; 1 switches zoom off (ablation).
        rotate_with_gripper: False keeps the world axes (the "fixed in-hand rotation" ablation).
        placement: ``"inside_out"`` (default) or ``"outside_in"`` (ablation).
        frame: ``"approach"`` (default: the top view looks along the fingers) or ``"gripper"``.
    """
    pose = as_tensor(pose)
    if pose.dim() != 2 or pose.shape[-1] != 7:
        raise ShapeError(f"pose: expected (B, 7), got {tuple(pose.shape)}")
    T = in_hand_frame(pose, rotate_with_gripper, frame)
    return cube_rig(T, stage_half_size(workspace, stage, zoom), image_size, placement)


@dataclass(frozen=True)
class RigConfig:
    """How the views of every stage are placed (the renderer's part of a policy config).

    Attributes:
        image_size: pixels per side of every view.
        zoom: field-of-view shrink per in-hand stage (stage ``i`` sees ``1 / zoom**i`` of the
            workspace); 1 switches zoom off.
        rotate_with_gripper: the in-hand rig turns with the gripper; False keeps world axes.
        in_hand_placement: ``"inside_out"`` (cameras at the gripper) or ``"outside_in"``.
        in_hand_frame: ``"approach"`` (the in-hand top view looks along the fingers) or
            ``"gripper"`` (the unturned gripper frame; its top view looks back at the wrist).
        splat_radius: point sprite radius in pixels.
    """

    image_size: int = 110
    zoom: float = 2.0
    rotate_with_gripper: bool = True
    in_hand_placement: Placement = "inside_out"
    in_hand_frame: InHandFrame = "approach"
    splat_radius: int = 1

    def __post_init__(self) -> None:
        if self.image_size < 1:
            raise ConfigError(f"rig.image_size: expected a positive number of pixels, got {self.image_size}")
        if self.zoom < 1.0:
            raise ConfigError(f"rig.zoom: expected >= 1 (1 = no zoom), got {self.zoom}")
        if self.splat_radius < 0:
            raise ConfigError(f"rig.splat_radius: expected >= 0, got {self.splat_radius}")
        if self.in_hand_placement not in ("inside_out", "outside_in"):
            raise ConfigError(
                f"rig.in_hand_placement: expected 'inside_out' or 'outside_in', got {self.in_hand_placement!r}"
            )
        if self.in_hand_frame not in ("approach", "gripper"):
            raise ConfigError(f"rig.in_hand_frame: expected 'approach' or 'gripper', got {self.in_hand_frame!r}")


def stage_rig(
    workspace: Workspace, rig: RigConfig, stage: int, pose: Tensor | None = None, batch_size: int = 1, device=None
) -> OrthographicCameras:
    """The cameras of ``stage``: the workspace rig at 0, the in-hand rig at ``pose`` after."""
    if stage == 0:
        return workspace_rig(workspace, rig.image_size, batch_size, device)
    if pose is None:
        raise ValueError(f"stage {stage}: an in-hand stage needs a gripper pose")
    return in_hand_rig(
        as_tensor(pose, device=device),
        workspace,
        stage,
        rig.image_size,
        zoom=rig.zoom,
        rotate_with_gripper=rig.rotate_with_gripper,
        placement=rig.in_hand_placement,
        frame=rig.in_hand_frame,
    )
