"""Camera models: calibrated pinhole RGB-D cameras (the data) and orthographic cameras (the renders).

Pixel convention, for both: ``u`` is the column and ``v`` the row. For pinhole cameras a pixel
``(u, v)`` with depth ``d`` is the camera-frame point ``K^-1 [u d, v d, d]`` (no half-pixel offset),
exactly as PyRep's ``pointcloud_from_depth_and_camera_params``; RLBench's negative focal lengths
are used as they are. For orthographic cameras continuous pixel coordinates put the *centre* of
pixel ``(row r, col c)`` at ``(u, v) = (c, r)``, so rounding a coordinate gives the pixel index.

Camera frames are x right, y down (image rows), z along the viewing direction; ``T_world_cam`` is
camera-to-world.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from vihe.errors import ShapeError, check_shape
from vihe.geometry.se3 import invert_transform

Tensor = torch.Tensor


# ------------------------------------------------------------------------------------- pinhole
@dataclass(frozen=True)
class PinholeCamera:
    """A calibrated pinhole camera of an RGB-D observation.

    Attributes:
        intrinsics: ``(3, 3)`` K (RLBench stores negative focal lengths; they are kept).
        extrinsics: ``(4, 4)`` T_world_cam, camera-to-world.
        near, far: the depth range the depth image was encoded with (metres).
        height, width: image size in pixels.
    """

    intrinsics: np.ndarray
    extrinsics: np.ndarray
    near: float
    far: float
    height: int
    width: int

    def __post_init__(self) -> None:
        check_shape("intrinsics", np.shape(self.intrinsics), (3, 3))
        check_shape("extrinsics", np.shape(self.extrinsics), (4, 4))

    def depth_to_world(self, depth: np.ndarray) -> np.ndarray:
        """World-frame point of every pixel. ``(H, W)`` metres ``-> (H, W, 3)`` float64.

        Pixels with non-finite depth give non-finite points; callers drop them.
        """
        depth = np.asarray(depth, dtype=np.float64)
        if depth.shape != (self.height, self.width):
            raise ShapeError(f"depth: expected shape ({self.height}, {self.width}), got {depth.shape}")
        v, u = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        pix = np.stack((u * depth, v * depth, depth), axis=-1)  # (H, W, 3)
        cam = pix @ np.linalg.inv(np.asarray(self.intrinsics, np.float64)).T
        T = np.asarray(self.extrinsics, np.float64)
        return cam @ T[:3, :3].T + T[:3, 3]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points. ``(N, 3) -> uv (N, 2), depth (N,)`` (camera z)."""
        points = np.asarray(points, np.float64)
        T_cam_world = np.linalg.inv(np.asarray(self.extrinsics, np.float64))
        cam = points @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        pix = cam @ np.asarray(self.intrinsics, np.float64).T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pix[:, :2] / pix[:, 2:3]
        return uv, cam[:, 2]

    def to_dict(self) -> dict:
        return {
            "intrinsics": np.asarray(self.intrinsics).tolist(),
            "extrinsics": np.asarray(self.extrinsics).tolist(),
            "near": float(self.near),
            "far": float(self.far),
            "height": int(self.height),
            "width": int(self.width),
        }


# -------------------------------------------------------------------------------- orthographic
@dataclass
class OrthographicCameras:
    """A batch of square orthographic cameras, ``B`` scenes x ``V`` views.

    A view sees the box ``|x| <= s, |y| <= s, near <= z <= far`` of its camera frame, where ``s`` is
    ``half_extent``; the box is imaged onto ``image_size x image_size`` pixels.

    Attributes:
        T_world_cam: ``(B, V, 4, 4)`` camera-to-world transforms.
        half_extent: ``(B, V)`` half the side of the imaged square, metres.
        near, far: ``(B, V)`` depth range along the camera z axis, metres.
        image_size: pixels per side.
        names: the view names, ``V`` of them.
    """

    T_world_cam: Tensor
    half_extent: Tensor
    near: Tensor
    far: Tensor
    image_size: int
    names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.T_world_cam.dim() != 4 or self.T_world_cam.shape[-2:] != (4, 4):
            raise ShapeError(f"T_world_cam: expected (B, V, 4, 4), got {tuple(self.T_world_cam.shape)}")
        bv = tuple(self.T_world_cam.shape[:2])
        for name in ("half_extent", "near", "far"):
            value = getattr(self, name)
            if tuple(value.shape) != bv:
                raise ShapeError(f"{name}: expected shape {bv}, got {tuple(value.shape)}")
        if self.names and len(self.names) != bv[1]:
            raise ShapeError(f"names: expected {bv[1]} view names, got {len(self.names)}")
        if int(self.image_size) < 1:
            raise ValueError(f"image_size: expected a positive integer, got {self.image_size}")

    # -- basic properties
    @property
    def batch_size(self) -> int:
        return self.T_world_cam.shape[0]

    @property
    def num_views(self) -> int:
        return self.T_world_cam.shape[1]

    @property
    def device(self) -> torch.device:
        return self.T_world_cam.device

    @property
    def T_cam_world(self) -> Tensor:
        """``(B, V, 4, 4)`` world-to-camera transforms."""
        return invert_transform(self.T_world_cam)

    @property
    def pixel_size(self) -> Tensor:
        """``(B, V)`` metres per pixel."""
        return 2 * self.half_extent / self.image_size

    def to(self, device=None, dtype=None) -> OrthographicCameras:
        fields = ("T_world_cam", "half_extent", "near", "far")
        return replace(self, **{f: getattr(self, f).to(device=device, dtype=dtype) for f in fields})

    def slice_batch(self, start: int, stop: int) -> OrthographicCameras:
        """Scenes ``start:stop`` of the batch."""
        fields = ("T_world_cam", "half_extent", "near", "far")
        return replace(self, **{f: getattr(self, f)[start:stop] for f in fields})

    def select_views(self, index: list[int]) -> OrthographicCameras:
        fields = ("T_world_cam", "half_extent", "near", "far")
        names = tuple(self.names[i] for i in index) if self.names else ()
        return replace(self, names=names, **{f: getattr(self, f)[:, index] for f in fields})

    def as_dict(self) -> dict[str, np.ndarray]:
        """Plain arrays for saving (npz): ``T_world_cam (B, V, 4, 4)``, ``half_extent`` ... ``(B, V)``."""
        return {
            "T_world_cam": self.T_world_cam.detach().cpu().numpy(),
            "half_extent": self.half_extent.detach().cpu().numpy(),
            "near": self.near.detach().cpu().numpy(),
            "far": self.far.detach().cpu().numpy(),
            "image_size": np.asarray(self.image_size),
            "view_names": np.asarray(self.names),
        }

    # -- projection, both ways
    def world_to_camera(self, points: Tensor) -> Tensor:
        """World points into every camera frame. ``(B, N, 3) -> (B, V, N, 3)``."""
        if points.dim() != 3 or points.shape[-1] != 3 or points.shape[0] != self.batch_size:
            raise ShapeError(f"points: expected ({self.batch_size}, N, 3), got {tuple(points.shape)}")
        T = self.T_cam_world.to(points.dtype)
        return torch.einsum("bvij,bnj->bvni", T[..., :3, :3], points) + T[:, :, None, :3, 3]

    def camera_to_pixels(self, cam_points: Tensor) -> tuple[Tensor, Tensor]:
        """Camera-frame points to continuous pixels and depth. ``(B, V, N, 3) -> (B, V, N, 2), (B, V, N)``."""
        scale = (self.image_size / (2 * self.half_extent)).to(cam_points.dtype)[..., None, None]
        uv = (cam_points[..., :2] + self.half_extent.to(cam_points.dtype)[..., None, None]) * scale - 0.5
        return uv, cam_points[..., 2]

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """World points to continuous pixel coordinates and depth in every view.

        ``(B, N, 3) -> uv (B, V, N, 2)`` (u = column, v = row, pixel centres at integers),
        ``depth (B, V, N)`` metres along each camera's z axis.
        """
        return self.camera_to_pixels(self.world_to_camera(points))

    def in_view(self, uv: Tensor, depth: Tensor) -> Tensor:
        """Which projections fall inside the image and the depth range. ``-> (B, V, N)`` bool."""
        lo, hi = -0.5, self.image_size - 0.5
        inside = (uv >= lo).all(-1) & (uv < hi).all(-1)
        return inside & (depth >= self.near[..., None]) & (depth <= self.far[..., None])

    def pixels_to_camera(self, uv: Tensor, depth: Tensor) -> Tensor:
        """Continuous pixels and depth to camera-frame points. ``(B, V, M, 2), (B, V, M) -> (B, V, M, 3)``."""
        s = self.half_extent.to(uv.dtype)[..., None, None]
        xy = (uv + 0.5) * (2 * s / self.image_size) - s
        return torch.cat((xy, depth.unsqueeze(-1)), -1)

    def unproject(self, uv: Tensor, depth: Tensor) -> Tensor:
        """Continuous pixels and depth to world points. ``(B, V, M, 2), (B, V, M) -> (B, V, M, 3)``."""
        cam = self.pixels_to_camera(uv, depth)
        T = self.T_world_cam.to(uv.dtype)
        return torch.einsum("bvij,bvmj->bvmi", T[..., :3, :3], cam) + T[:, :, None, :3, 3]

    def pixel_rays(self, uv: Tensor) -> tuple[Tensor, Tensor]:
        """Viewing rays of pixels: origins on the near plane and unit directions.

        ``(B, V, M, 2) -> origins (B, V, M, 3), directions (B, V, M, 3)`` in the world frame; every
        ray of an orthographic view shares the camera's z axis as its direction.
        """
        near = self.near.to(uv.dtype)[..., None].expand(uv.shape[:-1])
        origins = self.unproject(uv, near)
        direction = self.T_world_cam[..., :3, 2].to(uv.dtype)[:, :, None, :].expand(origins.shape)
        return origins, direction

    def pixel_centers(self, dtype=torch.float32) -> Tensor:
        """Continuous coordinates of every pixel centre, row-major. ``-> (H * W, 2)``."""
        n = self.image_size
        v, u = torch.meshgrid(
            torch.arange(n, device=self.device, dtype=dtype),
            torch.arange(n, device=self.device, dtype=dtype),
            indexing="ij",
        )
        return torch.stack((u.reshape(-1), v.reshape(-1)), -1)
