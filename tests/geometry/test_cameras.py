import numpy as np
import torch

from vihe.geometry.cameras import OrthographicCameras, PinholeCamera
from vihe.rendering.rigs import Workspace, in_hand_rig, workspace_rig


def pyrep_pointcloud(depth, extrinsics, intrinsics):
    """PyRep's pointcloud_from_depth_and_camera_params, transcribed (inverse projection matrix)."""
    h, w = depth.shape
    upc = np.stack(list(np.meshgrid(np.arange(w), np.arange(h))) + [np.ones((h, w))], -1).astype(np.float32)
    pc = upc * depth[..., None]
    C = extrinsics[:3, 3:4]
    R_inv = extrinsics[:3, :3].T
    ext = np.concatenate((R_inv, -R_inv @ C), -1)
    proj = np.concatenate([intrinsics @ ext, [[0, 0, 0, 1]]])
    proj_inv = np.linalg.inv(proj)[:3]
    homo = np.concatenate((pc, np.ones((h, w, 1))), -1)
    return (homo.reshape(-1, 4) @ proj_inv.T).reshape(h, w, 3)


def test_pinhole_back_projection_matches_pyrep():
    rng = np.random.default_rng(0)
    K = np.array([[-175.8, 0, 64], [0, -175.8, 64], [0, 0, 1.0]])
    ext = np.array([[0.17, 0.89, 0.42, -0.17], [0.98, -0.16, -0.07, 0.2], [0, 0.42, -0.91, 1.98], [0, 0, 0, 1]])
    ext[:3, :3] = np.linalg.qr(ext[:3, :3])[0] * np.sign(np.linalg.det(np.linalg.qr(ext[:3, :3])[0]))
    depth = rng.uniform(0.5, 2.5, size=(128, 96))
    cam = PinholeCamera(K, ext, 0.01, 3.2, 128, 96)
    np.testing.assert_allclose(cam.depth_to_world(depth), pyrep_pointcloud(depth, ext, K), atol=1e-9)
    uv, z = cam.project(cam.depth_to_world(depth).reshape(-1, 3))
    v, u = np.meshgrid(np.arange(128), np.arange(96), indexing="ij")
    np.testing.assert_allclose(uv, np.stack((u.ravel(), v.ravel()), -1), atol=1e-6)
    np.testing.assert_allclose(z, depth.ravel(), atol=1e-9)


def test_orthographic_project_unproject_round_trip():
    ws = Workspace()
    pose = torch.tensor([[0.2, 0.1, 1.1, 0.3, -0.2, 0.5, 0.78]])
    pose[:, 3:] /= pose[:, 3:].norm()
    for cams in (
        workspace_rig(ws, 50),
        in_hand_rig(pose, ws, 1, 50),
        in_hand_rig(pose, ws, 2, 50, placement="outside_in"),
    ):
        pts = torch.randn(1, 300, 3) * 0.2 + pose[:, None, :3]
        uv, depth = cams.project(pts)
        back = cams.unproject(uv, depth)
        torch.testing.assert_close(back, pts[:, None].expand_as(back), atol=1e-5, rtol=0)
        origins, dirs = cams.pixel_rays(uv)
        # The point lies on its pixel's ray, at its depth beyond the near plane.
        along = origins + dirs * (depth - cams.near[..., None]).unsqueeze(-1)
        torch.testing.assert_close(along, pts[:, None].expand_as(along), atol=1e-5, rtol=0)
        torch.testing.assert_close(dirs.norm(dim=-1), torch.ones_like(depth))


def test_pixel_centres_and_extent():
    ws = Workspace()
    cams = workspace_rig(ws, 10)
    top = cams.names.index("top")
    centres = cams.pixel_centers()  # (100, 2)
    world = cams.unproject(centres[None, None].expand(1, 5, 100, 2), torch.zeros(1, 5, 100))
    # top view: pixel (0, 0) is the +x, +y corner (image up = +x, image right = -y), half a pixel in
    corner = world[0, top, 0]
    torch.testing.assert_close(corner[:2], torch.tensor([0.7 - 0.05, 0.5 - 0.05]), atol=1e-6, rtol=0)
    torch.testing.assert_close(corner[2], torch.tensor(1.6))
    assert cams.pixel_size[0, top] == torch.tensor(0.1)


def test_in_view_mask():
    cams = workspace_rig(Workspace(), 20)
    inside = torch.tensor([[[0.2, 0.0, 1.1]]])
    outside = torch.tensor([[[3.0, 0.0, 1.1]]])
    assert cams.in_view(*cams.project(inside)).all()
    assert not cams.in_view(*cams.project(outside)).any()
    assert isinstance(cams.to(dtype=torch.float64), OrthographicCameras)
