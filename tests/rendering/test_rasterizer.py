import numpy as np
import pytest
import torch

from vihe.errors import ShapeError
from vihe.geometry.se3 import invert_transform, pose_to_matrix, quat_normalize, transform_points
from vihe.rendering.rasterizer import rasterize
from vihe.rendering.rigs import Workspace, in_hand_rig, workspace_rig
from vihe.testing.reference_rasterizer import reference_rasterize

WS = Workspace()


def random_scene(n, batch=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor(WS.bounds[:3])
    points = lo + torch.rand(batch, n, 3, generator=g) * 1.0
    colors = torch.rand(batch, n, 3, generator=g)
    return points, colors


def random_poses(batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    xyz = torch.tensor(WS.center) + (torch.rand(batch, 3, generator=g) - 0.5) * 0.6
    return torch.cat((xyz, quat_normalize(torch.randn(batch, 4, generator=g))), -1)


@pytest.mark.parametrize("radius", [0, 1, 2])
@pytest.mark.parametrize("stage", [0, 1, 2])
def test_matches_reference(radius, stage):
    points, colors = random_scene(400, batch=2, seed=radius + 10 * stage)
    size = 24
    if stage == 0:
        cams = workspace_rig(WS, size, batch_size=2)
    else:
        cams = in_hand_rig(random_poses(2, seed=stage), WS, stage, size)
    out = rasterize(points, colors, cams, splat_radius=radius)
    for b in range(2):
        for v in range(cams.num_views):
            ref_img, ref_mask, ref_idx = reference_rasterize(
                points[b].numpy(),
                colors[b].numpy(),
                cams.T_world_cam[b, v].numpy(),
                float(cams.half_extent[b, v]),
                float(cams.near[b, v]),
                float(cams.far[b, v]),
                size,
                radius,
            )
            assert np.array_equal(out.mask[b, v].numpy(), ref_mask)
            assert np.array_equal(out.point_index[b, v].numpy(), ref_idx)
            np.testing.assert_allclose(out.images[b, v].numpy(), ref_img, atol=2e-6)


def test_padding_points_are_ignored():
    points, colors = random_scene(300, batch=2, seed=3)
    valid = torch.ones(2, 300, dtype=torch.bool)
    valid[1, 150:] = False
    cams = workspace_rig(WS, 32, batch_size=2)
    out = rasterize(points, colors, cams, valid=valid)
    alone = rasterize(points[1:, :150], colors[1:, :150], workspace_rig(WS, 32, 1))
    assert torch.equal(out.images[1], alone.images[0])
    assert torch.equal(out.mask[1], alone.mask[0])


def test_nan_and_out_of_view_points_are_dropped():
    points, colors = random_scene(200, seed=4)
    bad = points.clone()
    bad[0, :50] = float("nan")
    bad[0, 50:60] = torch.tensor([10.0, 10.0, 10.0])
    cams = workspace_rig(WS, 32)
    out = rasterize(bad, colors, cams)
    ref = rasterize(points[:, 60:], colors[:, 60:], cams)
    assert torch.equal(out.mask, ref.mask)
    assert torch.equal(out.images, ref.images)
    assert (out.point_index[out.mask] >= 60).all()


def test_empty_cloud_renders_background():
    cams = workspace_rig(WS, 16)
    out = rasterize(torch.zeros(1, 0, 3), torch.zeros(1, 0, 3), cams, background=-1.0)
    assert not out.mask.any() and (out.images == -1).all()


def test_plane_renders_analytic_depth_and_xyz():
    # A dense horizontal plane at z = 0.9 seen by the top camera of the workspace rig.
    n = 200
    xs, ys = torch.meshgrid(torch.linspace(-0.29, 0.69, n), torch.linspace(-0.49, 0.49, n), indexing="ij")
    plane = torch.stack((xs, ys, torch.full_like(xs, 0.9)), -1).reshape(1, -1, 3)
    cams = workspace_rig(WS, 64)
    out = rasterize(plane, torch.full_like(plane, 0.5), cams, splat_radius=1)
    top = cams.names.index("top")
    camera_z = float(cams.T_world_cam[0, top, 2, 3])
    assert camera_z == pytest.approx(1.6)
    m = out.mask[0, top]
    assert m.float().mean() > 0.9
    depth = out.depth[0, top][m]
    torch.testing.assert_close(depth, torch.full_like(depth, camera_z - 0.9), atol=1e-6, rtol=0)
    torch.testing.assert_close(out.xyz[0, top, 2][m], torch.full_like(depth, 0.9), atol=1e-6, rtol=0)
    # Every drawn pixel's xyz re-projects to within the sprite of that pixel.
    uv, _ = cams.select_views([top]).project(out.xyz[0, top][:, m].T[None])
    v, u = torch.nonzero(m, as_tuple=True)
    assert (uv[0, 0] - torch.stack((u, v), -1).float()).abs().max() <= 1.5 + 1e-4


def test_box_faces_seen_by_side_cameras():
    # Surface samples of an axis-aligned box; each outside-in view sees the face towards it.
    lo, hi = torch.tensor([0.0, -0.2, 0.8]), torch.tensor([0.4, 0.2, 1.2])
    g = torch.Generator().manual_seed(0)
    faces = []
    for axis in range(3):
        for value in (lo[axis], hi[axis]):
            p = lo + torch.rand(6000, 3, generator=g) * (hi - lo)
            p[:, axis] = value
            faces.append(p)
    box = torch.cat(faces)[None]
    cams = workspace_rig(WS, 48)
    out = rasterize(box, torch.rand_like(box), cams, splat_radius=1)
    expect = {"top": (2, hi[2]), "front": (0, hi[0]), "back": (0, lo[0]), "left": (1, hi[1]), "right": (1, lo[1])}
    for v, name in enumerate(cams.names):
        axis, value = expect[name]
        m = out.mask[0, v]
        assert m.sum() > 50
        torch.testing.assert_close(out.xyz[0, v, axis][m], torch.full_like(out.xyz[0, v, axis][m], float(value)))
        cam_pos = cams.T_world_cam[0, v, :3, 3]
        torch.testing.assert_close(
            out.depth[0, v][m],
            torch.full_like(out.depth[0, v][m], abs(float(cam_pos[axis] - value))),
            atol=1e-5,
            rtol=0,
        )


@pytest.mark.parametrize("placement", ["inside_out", "outside_in"])
@pytest.mark.parametrize("stage", [1, 2])
def test_in_hand_rig_equals_transformed_scene(placement, stage):
    points, colors = random_scene(3000, batch=3, seed=stage)
    pose = random_poses(3, seed=7 + stage)
    T = pose_to_matrix(pose)
    hand = rasterize(points, colors, in_hand_rig(pose, WS, stage, 40, placement=placement))
    local_points = transform_points(invert_transform(T), points)
    identity = torch.tensor([[0.0, 0, 0, 0, 0, 0, 1]]).expand(3, 7)
    canonical = rasterize(local_points, colors, in_hand_rig(identity, WS, stage, 40, placement=placement))
    same = hand.mask == canonical.mask
    assert same.float().mean() > 0.995  # float rounding may move a point across a pixel edge
    both = hand.mask & canonical.mask & (hand.point_index == canonical.point_index)
    assert both.sum() > 0.99 * hand.mask.sum()
    hand_local_xyz = transform_points(invert_transform(T)[:, None], hand.xyz.flatten(3).transpose(-1, -2))
    canon_xyz = canonical.xyz.flatten(3).transpose(-1, -2)
    sel = both.flatten(2)
    torch.testing.assert_close(hand_local_xyz[sel], canon_xyz[sel], atol=1e-5, rtol=0)
    torch.testing.assert_close(hand.depth[both], canonical.depth[both], atol=1e-5, rtol=0)
    torch.testing.assert_close(hand.rgb.permute(0, 1, 3, 4, 2)[both], canonical.rgb.permute(0, 1, 3, 4, 2)[both])


def test_bad_shapes_raise():
    cams = workspace_rig(WS, 8)
    with pytest.raises(ShapeError, match="points"):
        rasterize(torch.zeros(1, 5, 2), torch.zeros(1, 5, 2), cams)
    with pytest.raises(ShapeError, match="colors"):
        rasterize(torch.zeros(1, 5, 3), torch.zeros(1, 4, 3), cams)
    with pytest.raises(ShapeError, match="batch"):
        rasterize(torch.zeros(2, 5, 3), torch.zeros(2, 5, 3), cams)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    points, colors = random_scene(5000, batch=2)
    cams = workspace_rig(WS, 64, 2)
    cpu = rasterize(points, colors, cams)
    pose = random_poses(2).cuda()
    p, c = points.cuda(), colors.cuda()
    rasterize(p, c, in_hand_rig(pose, WS, 1, 64))  # warm the per-device caches
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")  # any host synchronisation raises from here on
    try:
        gpu = rasterize(p, c, workspace_rig(WS, 64, 2, device="cuda"))
        rasterize(p, c, in_hand_rig(pose, WS, 2, 64))
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert torch.equal(cpu.mask, gpu.mask.cpu())
    torch.testing.assert_close(cpu.images, gpu.images.cpu())


def test_cpu_chunking_gives_the_same_result(monkeypatch):
    import vihe.rendering.rasterizer as r

    points, colors = random_scene(500, batch=5, seed=11)
    valid = torch.rand(5, 500, generator=torch.Generator().manual_seed(1)) > 0.2
    cams = in_hand_rig(random_poses(5), WS, 1, 20)
    whole = rasterize(points, colors, cams, valid=valid)
    monkeypatch.setattr(r, "_CPU_PAIRS_PER_CHUNK", 2 * 500 * 5)
    chunked = rasterize(points, colors, cams, valid=valid)
    assert torch.equal(whole.images, chunked.images) and torch.equal(whole.point_index, chunked.point_index)


@pytest.mark.parametrize("placement", ["inside_out", "outside_in"])
@pytest.mark.parametrize("radius", [0, 1, 2])
def test_culling_to_the_frusta_gives_the_same_render(monkeypatch, placement, radius):
    import vihe.rendering.rasterizer as r

    B, size = 3, 20
    cams = in_hand_rig(random_poses(B, seed=radius), WS, 2, size, placement=placement)
    points, colors = random_scene(3000, batch=B, seed=radius)
    # Points on the box's faces and corners (the cube of the rig), where rounding decides.
    T_box_world, lower, upper = r.frusta_box(cams)
    g = torch.Generator().manual_seed(radius)
    on_faces = lower[:, None] + torch.rand(B, 400, 3, generator=g, dtype=torch.float64) * (upper - lower)[:, None]
    axis = torch.randint(0, 3, (B, 400), generator=g)
    side = torch.where(torch.rand(B, 400, 1, generator=g) < 0.5, lower[:, None], upper[:, None])
    on_faces.scatter_(2, axis[..., None], side.gather(2, axis[..., None]))
    world = transform_points(invert_transform(T_box_world), on_faces).float()
    points = torch.cat((points, world), 1)
    colors = torch.cat((colors, torch.rand(B, 400, 3, generator=g)), 1)
    points[0, 5] = float("nan")
    valid = torch.rand(B, points.shape[1], generator=g) > 0.1
    calls = []
    original = r._cull_to_frusta
    monkeypatch.setattr(r, "_cull_to_frusta", lambda *a: calls.append(1) or original(*a))
    monkeypatch.setattr(r, "_CPU_CULL_BELOW", 1.0)
    culled = rasterize(points, colors, cams, valid=valid, splat_radius=radius)
    whole = rasterize(points, colors, cams, valid=valid, splat_radius=radius, cull=False)
    assert calls == [1] and whole.mask.any()
    assert torch.equal(whole.mask, culled.mask) and torch.equal(whole.point_index, culled.point_index)
    assert torch.equal(whole.images, culled.images)


def test_frusta_box_of_a_cube_rig_is_its_cube():
    from vihe.rendering.rasterizer import frusta_box
    from vihe.rendering.rigs import cube_rig

    T = pose_to_matrix(random_poses(2, seed=4))
    for placement in ("inside_out", "outside_in"):
        cams = cube_rig(T, 0.2, 16, placement)
        T_box_world, lower, upper = frusta_box(cams)
        corners = lower[:, None] + torch.tensor([[0, 0, 0], [1, 1, 1]], dtype=torch.float64) * (upper - lower)[:, None]
        world = transform_points(invert_transform(T_box_world), corners)
        # The box's diagonal is the cube's: centred on the rig origin, side 0.4.
        torch.testing.assert_close(world.mean(1), T[:, :3, 3].double(), atol=1e-6, rtol=0)
        torch.testing.assert_close(upper - lower, torch.full((2, 3), 0.4, dtype=torch.float64), atol=1e-6, rtol=0)
