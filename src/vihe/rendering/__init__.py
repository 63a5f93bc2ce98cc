"""The pure-PyTorch orthographic point renderer and its camera rigs."""

from vihe.rendering.rasterizer import CHANNELS, Render, rasterize
from vihe.rendering.rigs import VIEW_NAMES, RigConfig, Workspace, cube_rig, in_hand_rig, stage_rig, workspace_rig

__all__ = [
    "CHANNELS",
    "VIEW_NAMES",
    "Render",
    "RigConfig",
    "Workspace",
    "cube_rig",
    "in_hand_rig",
    "rasterize",
    "stage_rig",
    "workspace_rig",
]
