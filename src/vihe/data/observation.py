"""The observation of one decision: calibrated RGB-D images plus proprioception, and the robot's
low-dimensional state that a recorded frame holds.

This is the boundary type between data sources (RLBench episodes, simulators, a real robot) and
the policy; nothing downstream knows where an observation came from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vihe.errors import ShapeError
from vihe.geometry.cameras import PinholeCamera


@dataclass(frozen=True)
class LowDimState:
    """The proprioceptive record of one frame, whatever the episode format (the fields of
    RLBench's Observation we use); :meth:`Observation.from_state` adds the images."""

    gripper_pose: np.ndarray  # (7,) xyz + quaternion xyzw
    gripper_open: float
    gripper_joint_positions: np.ndarray  # (2,)
    joint_positions: np.ndarray  # (7,)
    joint_velocities: np.ndarray  # (7,)
    ignore_collisions: float
    misc: dict  # the format's other per-frame data (RLBench: camera parameters); empty for native


@dataclass
class CameraObservation:
    """One camera's view at one instant.

    Attributes:
        rgb: ``(H, W, 3)`` uint8.
        depth: ``(H, W)`` float32 metres along the optical axis; NaN or inf where there is no
            reading (those pixels are dropped from point clouds).
        camera: intrinsics, extrinsics (camera-to-world) and the depth range.
        mask: optional ``(H, W)`` int32 segmentation (RLBench object handles).
    """

    rgb: np.ndarray
    depth: np.ndarray
    camera: PinholeCamera
    mask: np.ndarray | None = None
    name: str = "camera"

    def __post_init__(self) -> None:
        h, w = self.camera.height, self.camera.width
        if self.rgb.shape != (h, w, 3):
            raise ShapeError(f"{self.name} rgb: expected ({h}, {w}, 3), got {self.rgb.shape}")
        if self.rgb.dtype != np.uint8:
            raise ShapeError(f"{self.name} rgb: expected uint8, got {self.rgb.dtype}")
        if self.depth.shape != (h, w):
            raise ShapeError(f"{self.name} depth: expected ({h}, {w}), got {self.depth.shape}")
        if self.mask is not None and self.mask.shape != (h, w):
            raise ShapeError(f"{self.name} mask: expected ({h}, {w}), got {self.mask.shape}")


@dataclass
class Observation:
    """Everything the policy sees at a keyframe decision.

    Attributes:
        cameras: name -> :class:`CameraObservation`.
        gripper_pose: ``(7,)`` ``[x, y, z, qx, qy, qz, qw]`` in the world frame.
        gripper_open: 1.0 open, 0.0 closed.
        gripper_joint_positions: ``(2,)`` finger joint positions (metres).
        ignore_collisions: the collision flag recorded with this frame (RLBench's convention).
        joint_positions, joint_velocities: ``(J,)`` arm joints, when known.
        points, colors: a world-frame cloud fused elsewhere (``(N, 3)`` float32 metres, ``(N, 3)``
            uint8), used instead of ``cameras`` when given (a policy server's point requests).
    """

    cameras: dict[str, CameraObservation]
    gripper_pose: np.ndarray
    gripper_open: float
    gripper_joint_positions: np.ndarray = field(default_factory=lambda: np.zeros(2))
    ignore_collisions: float = 0.0
    joint_positions: np.ndarray | None = None
    joint_velocities: np.ndarray | None = None
    points: np.ndarray | None = None
    colors: np.ndarray | None = None

    @classmethod
    def from_state(cls, cameras: dict[str, CameraObservation], state: LowDimState) -> Observation:
        """The cameras plus the robot state of a recorded frame."""
        return cls(
            cameras=cameras,
            gripper_pose=state.gripper_pose,
            gripper_open=state.gripper_open,
            gripper_joint_positions=state.gripper_joint_positions,
            ignore_collisions=state.ignore_collisions,
            joint_positions=state.joint_positions,
            joint_velocities=state.joint_velocities,
        )

    def __post_init__(self) -> None:
        self.gripper_pose = np.asarray(self.gripper_pose, dtype=np.float64)
        if self.gripper_pose.shape != (7,):
            raise ShapeError(f"gripper_pose: expected (7,) [x, y, z, qx, qy, qz, qw], got {self.gripper_pose.shape}")
        self.gripper_joint_positions = np.asarray(self.gripper_joint_positions, dtype=np.float64)
        if self.gripper_joint_positions.shape != (2,):
            raise ShapeError(f"gripper_joint_positions: expected (2,), got {self.gripper_joint_positions.shape}")
        if (self.points is None) != (self.colors is None):
            raise ShapeError("points and colors: give both or neither")
        if self.points is not None and (
            self.points.ndim != 2 or self.points.shape[1:] != (3,) or self.colors.shape != self.points.shape
        ):
            raise ShapeError(f"points, colors: expected (N, 3) each, got {self.points.shape} and {self.colors.shape}")
