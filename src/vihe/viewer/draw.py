"""Puts a :class:`~vihe.viewer.scene.EpisodeView` / :class:`~vihe.viewer.scene.FrameView` into a
viser scene (``server.scene``): the same calls build the live viewer and the ``--html`` file.

Scene tree: ``/workspace``, ``/trajectory``, ``/keyframes/...`` (the episode), and per frame
``/frame/cloud``, ``/frame/gripper``, ``/frame/target`` and ``/frame/stage<s>/{rig, cameras,
candidates, pose, label}``. viser follows the OpenCV camera convention (x right, y down, z
forward), as vihe's cameras do, so a frustum's image is the view as rendered.
"""

from __future__ import annotations

import numpy as np
import torch

from vihe.geometry.se3 import matrix_to_quat, xyzw_to_wxyz
from vihe.viewer.markdown import escape_markdown_html
from vihe.viewer.scene import EpisodeView, FrameView, StageView

STAGE_COLORS = ((255, 140, 0), (220, 0, 220), (0, 190, 255))  # stage 0, 1, 2
COLOR_NAMES = ("orange", "magenta", "light blue")
VIEW_DIRECTION = np.array([1.3, 0.9, 0.9])  # the initial camera, from the workspace centre (times its size)
RECORDED_COLOR = (0, 170, 0)  # the recorded keyframe a decision is to reach
KEYFRAME_COLOR = (120, 120, 120)
WORKSPACE_COLOR = (90, 90, 90)
CLOUD_POINT_SIZE = 0.004  # metres: about the RLBench cloud's spacing at 128 px


def matrix_to_wxyz(R: np.ndarray) -> np.ndarray:
    """A rotation matrix's unit quaternion in viser's order (w, x, y, z)."""
    return np.asarray(xyzw_to_wxyz(matrix_to_quat(torch.as_tensor(R, dtype=torch.float64)).numpy()))


def cube_edges(T_world: np.ndarray, half: float | np.ndarray) -> np.ndarray:
    """The 12 edges of the box ``|x|, |y|, |z| <= half`` in frame ``T_world`` ``(4, 4)``. ``-> (12, 2, 3)``."""
    half = np.broadcast_to(np.asarray(half, np.float64), (3,))
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    pairs = [(a, b) for a in range(8) for b in range(a + 1, 8) if np.abs(corners[a] - corners[b]).sum() == 2]
    world = (corners * half) @ T_world[:3, :3].T + T_world[:3, 3]
    return np.stack([[world[a], world[b]] for a, b in pairs]).astype(np.float32)


def gripper_lines(finger: float = 0.05, width: float = 0.04) -> np.ndarray:
    """A two-finger gripper in its own frame (fingers along +z, opening along y, the pose's point
    between the fingertips). ``-> (4, 2, 3)``."""
    return np.array(
        [
            [[0, -width, -finger], [0, width, -finger]],  # palm
            [[0, -width, -finger], [0, -width, 0]],  # fingers
            [[0, width, -finger], [0, width, 0]],
            [[0, 0, -finger], [0, 0, -2 * finger]],  # wrist
        ],
        np.float32,
    )


def add_gripper(scene, name: str, pose: np.ndarray, color, axes: bool = True, thickness: float = 0.004) -> None:
    """A gripper marker at ``pose`` (xyz + xyzw) with its frame's red/green/blue axes."""
    wxyz, position = xyzw_to_wxyz(np.asarray(pose[3:], np.float64)), np.asarray(pose[:3], np.float64)
    scene.add_frame(name, wxyz=wxyz, position=position, show_axes=axes, axes_length=0.07, axes_radius=0.005)
    lines = gripper_lines()
    scene.add_line_segments(
        f"{name}/shape", lines, np.broadcast_to(np.asarray(color, np.uint8), lines.shape), thickness=thickness
    )


def candidate_colors(scores: np.ndarray) -> np.ndarray:
    """Scores in [0, 1] -> purple (weak) ... yellow (best). ``(K,) -> (K, 3)`` uint8."""
    low, high = np.array([70, 0, 150], np.float32), np.array([255, 230, 0], np.float32)
    return (low + scores[:, None] * (high - low)).astype(np.uint8)


def draw_episode(scene, view: EpisodeView) -> None:
    """The episode-wide content: workspace cube, gripper trajectory, recorded keyframe markers."""
    lo, hi = np.asarray(view.bounds[:3]), np.asarray(view.bounds[3:])
    T = np.eye(4)
    T[:3, 3] = (lo + hi) / 2
    edges = cube_edges(T, (hi - lo) / 2)
    scene.add_line_segments("/workspace", edges, np.full(edges.shape, WORKSPACE_COLOR, np.uint8), thickness=0.003)
    path = view.trajectory
    if len(path) > 1:
        segments = np.stack((path[:-1], path[1:]), 1)
        scene.add_line_segments("/trajectory", segments, np.full(segments.shape, (60, 110, 230), np.uint8))
    for k, pose in zip(view.keyframes, view.keyframe_poses):
        add_gripper(scene, f"/keyframes/k{k}", pose, KEYFRAME_COLOR, axes=False, thickness=0.002)


def draw_frame(
    scene, view: EpisodeView, frame: FrameView, show_views: bool = True, show_cloud: bool = True
) -> list[str]:
    """One frame under ``/frame``. ``-> the lines of its summary`` (markdown)."""
    scene.add_point_cloud(
        "/frame/cloud",
        frame.points,
        frame.colors,
        point_size=CLOUD_POINT_SIZE,
        point_shape="circle",
        visible=show_cloud,
    )
    add_gripper(scene, "/frame/gripper", frame.gripper_pose, (30, 30, 30))
    # The folder name and the instruction are the episode's: escaped, so they show as written.
    folder, instruction = escape_markdown_html(view.path.name), escape_markdown_html(repr(view.instruction))
    lines = [f"**frame {frame.frame}** of {folder}, decision {frame.step}: {instruction}"]
    if frame.target_pose is not None:
        add_gripper(scene, "/frame/target", frame.target_pose, RECORDED_COLOR, thickness=0.006)
        lines.append(f"green: the recorded keyframe {frame.target_keyframe} this decision is to reach")
    gallery = Gallery(view.bounds, len(frame.stages))
    for stage in frame.stages:
        lines.append(draw_stage(scene, stage))
        if show_views:
            gallery.draw_row(scene, stage)
    if frame.stages and show_views:
        gallery.draw_titles(scene, frame.stages[0].view_names)
    return lines


def draw_stage(scene, stage: StageView) -> str:
    """A stage's rig cube, its five cameras (frusta at their positions), its candidates and its pose."""
    color = STAGE_COLORS[stage.stage % len(STAGE_COLORS)]
    root = f"/frame/stage{stage.stage}"
    edges = cube_edges(stage.T_world_rig, stage.half_size)
    scene.add_line_segments(f"{root}/rig", edges, np.full(edges.shape, color, np.uint8), thickness=0.002)
    for v, name in enumerate(stage.view_names):
        # Orthographic views have no apex: the frustum marks where each camera sits and where it looks.
        T = stage.T_world_cam[v]
        scene.add_camera_frustum(
            f"{root}/cameras/{name}",
            fov=np.pi / 3,
            aspect=1.0,
            scale=0.15 * float(stage.half_extent[v]),
            thickness=0.0015,
            color=color,
            wxyz=matrix_to_wxyz(T[:3, :3]),
            position=T[:3, 3],
        )
    if len(stage.candidates):
        scene.add_point_cloud(
            f"{root}/candidates", stage.candidates, candidate_colors(stage.scores), point_size=0.4 * stage.spacing
        )
    add_gripper(scene, f"{root}/pose", stage.pose, color, thickness=0.006)
    return f"stage {stage.stage} ({COLOR_NAMES[stage.stage % len(COLOR_NAMES)]}): {stage_summary(stage)}"


def stage_summary(stage: StageView) -> str:
    flags = f"open={stage.open} collision_avoidance={stage.collision}"
    if stage.error_cm is None:
        return flags
    return f"{stage.error_cm:.2f} cm, {stage.error_deg:.1f} deg from the recorded keyframe; {flags}"


class Gallery:
    """The rendered views with their heatmaps, one row per stage, on a wall beyond the workspace
    facing the initial camera (drawn on the rig's faces they would hide the scene)."""

    def __init__(self, bounds, stages: int) -> None:
        lo, hi = np.asarray(bounds[:3], np.float64), np.asarray(bounds[3:], np.float64)
        size = float(np.max(hi - lo))
        self.tile, self.gap = 0.2 * size, 0.02 * size
        toward_viewer = VIEW_DIRECTION[:2] / np.linalg.norm(VIEW_DIRECTION[:2])
        forward = np.array([-toward_viewer[0], -toward_viewer[1], 0.0])  # the viewer's horizontal gaze
        down = np.array([0.0, 0.0, -1.0])
        self.right = np.cross(down, forward)
        self.R = np.stack((self.right, down, forward), 1)  # OpenCV image frame: x right, y down, z away
        center = (lo + hi) / 2
        self.origin = center + forward * (0.5 * size + self.gap)  # the wall's bottom centre
        self.origin[2] = hi[2] + self.gap
        self.stages = stages

    def _cell(self, row: int, col: int, cols: int = 5) -> np.ndarray:
        step = self.tile + self.gap
        x = (col - (cols - 1) / 2) * step
        z = (self.stages - 1 - row) * step + self.tile / 2  # stage 0 on top
        return self.origin + self.right * x + np.array([0.0, 0.0, z])

    def draw_row(self, scene, stage: StageView) -> None:
        wxyz = matrix_to_wxyz(self.R)
        for v, name in enumerate(stage.view_names):
            scene.add_image(
                f"/frame/stage{stage.stage}/views/{name}",
                stage.views[v],
                self.tile,
                self.tile,
                wxyz=wxyz,
                position=self._cell(stage.stage, v, len(stage.view_names)),
            )
        left = self._cell(stage.stage, 0, len(stage.view_names)) - self.right * (0.5 * self.tile + self.gap)
        text = f"stage {stage.stage}" + (
            "" if stage.error_cm is None else f": {stage.error_cm:.1f} cm, {stage.error_deg:.1f} deg"
        )
        scene.add_label(f"/frame/stage{stage.stage}/views/label", text, position=left, anchor="center-right")

    def draw_titles(self, scene, names: tuple[str, ...]) -> None:
        for v, name in enumerate(names):
            top = self._cell(0, v, len(names)) + np.array([0.0, 0.0, 0.5 * self.tile + self.gap])
            scene.add_label(f"/frame/views/{name}", name, position=top, anchor="bottom-center")
