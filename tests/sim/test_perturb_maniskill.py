"""``--perturb`` in ManiSkill: each factor changes what it says (the cameras really move and their
extrinsics say where, colours, lights, masses, distractors on free table space, depth noise) and
leaves the rest of the episode as the plain one; the same seed gives the same perturbation.

Needs the ``sim`` extra (and a Vulkan device or ``scripts/fetch_vulkan.sh``); skipped without it.
"""

from __future__ import annotations

import numpy as np
import pytest

from vihe.sim.perturb import parse_perturbations

SEED = 3
CV_IN_MANISKILL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Columns: OpenCV's camera axes (right, down, forward) in ManiSkill's (forward, left, up)."""


@pytest.fixture(scope="module")
def env():
    from vihe.sim.maniskill_env import ManiSkillEnv

    env = ManiSkillEnv("StackCube-v1", image_size=64)
    yield env
    env.close()


def _episode(env, perturb: str | None, seed: int = SEED):
    env.set_perturbations(parse_perturbations(perturb))
    env.reset(seed)
    return env.observe()


def _p(actor) -> np.ndarray:
    return actor.pose.p.cpu().numpy()[0].astype(np.float64)


@pytest.mark.needs_sim
def test_camera_pose_moves_every_fixed_camera_by_the_drawn_amount_and_the_extrinsics_say_so(env):
    from vihe.data.pointcloud import fuse_point_cloud
    from vihe.sim.maniskill import FIXED_CAMERAS, WORKSPACE
    from vihe.sim.perturb import euler_xyz_to_matrix

    plain = _episode(env, None)
    cubes = (_p(env.env.unwrapped.cubeA), _p(env.env.unwrapped.cubeB))
    moved = _episode(env, "camera_pose")
    record = env.perturbation_record()
    assert set(record) == {"camera_pose"} and set(record["camera_pose"]) == set(FIXED_CAMERAS)
    for name, (dp, de) in env.perturbation.camera_pose.items():
        before, after = plain.cameras[name].camera.extrinsics, moved.cameras[name].camera.extrinsics
        np.testing.assert_allclose(after[:3, 3], before[:3, 3] + dp, atol=1e-5)
        # turned about its own axes: R_cv' = R_ms E C = R_cv C^T E C
        turn = CV_IN_MANISKILL.T @ euler_xyz_to_matrix(de) @ CV_IN_MANISKILL
        np.testing.assert_allclose(after[:3, :3], before[:3, :3] @ turn, atol=1e-5)
        assert np.abs(moved.cameras[name].rgb.astype(int) - plain.cameras[name].rgb).mean() > 5, name  # it moved
        assert record["camera_pose"][name]["position_delta_m"] == pytest.approx(list(dp), abs=1e-5)
    np.testing.assert_array_equal(moved.cameras["wrist"].camera.extrinsics, plain.cameras["wrist"].camera.extrinsics)
    # the scene is the plain episode's; with the true calibration each camera's cloud keeps the table
    # where the unmoved camera saw it (its height, within a millimetre or two of depth rounding)
    np.testing.assert_array_equal(_p(env.env.unwrapped.cubeA), cubes[0])
    for name in FIXED_CAMERAS:
        heights = []
        for obs in (plain, moved):
            points, _ = fuse_point_cloud(obs, (name,), WORKSPACE)
            table = points[points[:, 2] < 0.015, 2]
            assert len(table) > 0.5 * len(points) and np.percentile(np.abs(table), 90) < 0.012, name
            heights.append(np.median(table))
        assert abs(heights[1] - heights[0]) < 0.002, (name, heights)
    points, _ = fuse_point_cloud(moved, tuple(FIXED_CAMERAS), WORKSPACE)
    for cube in cubes:  # and each cube's top face (4 cm up) where the cube is
        top = points[(np.linalg.norm(points[:, :2] - cube[:2], axis=1) < 0.015) & (points[:, 2] < 0.1)]  # not the arm
        assert len(top) >= 3 and abs(top[:, 2].max() - 0.04) < 0.01


@pytest.mark.needs_sim
def test_colors_lights_and_physics_change_what_they_name_and_nothing_else(env):
    import sapien

    plain = _episode(env, None)
    base = env.env.unwrapped

    def colors(actor):
        body = actor._objs[0].find_component_by_type(sapien.render.RenderBodyComponent)
        return [p.material.base_color[:3] for s in body.render_shapes for p in s.parts]

    def body(actor):
        return actor._objs[0].find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)

    mass = {n: body(getattr(base, n)).mass for n in ("cubeA", "cubeB")}
    friction = body(base.cubeA).collision_shapes[0].physical_material.static_friction
    ambient = np.asarray(base.scene.sub_scenes[0].render_system.ambient_light)
    lights = [np.asarray(light.color) for light in base.scene.sub_scenes[0].render_system.lights]
    poses = {n: _p(getattr(base, n)) for n in ("cubeA", "cubeB")}

    perturbed = _episode(env, "table_color,object_color,receiver_color,light,physics")
    base, draw, record = env.env.unwrapped, env.perturbation, env.perturbation_record()
    assert set(record) == {"table_color", "object_color", "receiver_color", "light", "physics"}
    assert record["table_color"] == pytest.approx(list(draw.table_color), abs=1e-5)
    for actor, rgb in ((base.table_scene.table, draw.table_color), (base.cubeA, draw.object_color)):
        assert all(np.allclose(c, rgb) for c in colors(actor))
    assert all(np.allclose(c, draw.receiver_color) for c in colors(base.cubeB))
    ambient_add, directional_add, scale = draw.light
    np.testing.assert_allclose(base.scene.sub_scenes[0].render_system.ambient_light, (ambient + ambient_add) * scale)
    for light, before in zip(base.scene.sub_scenes[0].render_system.lights, lights, strict=True):
        np.testing.assert_allclose(light.color, (before + directional_add) * scale, rtol=1e-6)
    mass_scale, friction_scale = draw.physics
    assert body(base.cubeA).mass == pytest.approx(mass["cubeA"] * mass_scale, rel=1e-5)
    assert body(base.cubeB).mass == pytest.approx(mass["cubeB"], rel=1e-6)  # the receiver keeps its own
    material = body(base.cubeA).collision_shapes[0].physical_material
    assert material.static_friction == pytest.approx(friction * friction_scale, rel=1e-5)
    assert body(base.cubeB).collision_shapes[0].physical_material.static_friction == pytest.approx(friction)
    # the images show it; the cameras and the scene are the plain episode's
    front = perturbed.cameras["front"]
    assert np.abs(front.rgb.astype(int) - plain.cameras["front"].rgb).mean() > 10
    np.testing.assert_array_equal(front.camera.extrinsics, plain.cameras["front"].camera.extrinsics)
    np.testing.assert_allclose(front.depth, plain.cameras["front"].depth, equal_nan=True)
    for n, p in poses.items():
        np.testing.assert_array_equal(_p(getattr(base, n)), p)

    # the table's pixels have the drawn hue (no longer the wood's)
    def table_pixels(view):
        return view.rgb[np.abs(view.camera.depth_to_world(view.depth)[..., 2]) < 0.01].astype(float)

    def cosine(a, b):
        return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))

    wood, flat = table_pixels(plain.cameras["front"]), table_pixels(front)
    assert cosine(flat.mean(0), np.asarray(draw.table_color)) > max(0.99, cosine(wood.mean(0), draw.table_color))
    # and a plain episode after it is plain again (the scene is rebuilt)
    again = _episode(env, None)
    np.testing.assert_array_equal(again.cameras["front"].rgb, plain.cameras["front"].rgb)


@pytest.mark.needs_sim
def test_table_texture_and_background_texture_the_table_and_the_floor_and_nothing_else(env):
    import sapien

    def world_z(view):
        return view.camera.depth_to_world(view.depth)[..., 2]

    def textures(actor):
        body = actor._objs[0].find_component_by_type(sapien.render.RenderBodyComponent)
        return [p.material for s in body.render_shapes for p in s.parts]

    plain = _episode(env, None).cameras["left_shoulder"]
    table, floor = np.abs(world_z(plain)) < 0.01, world_z(plain) < -0.5
    assert table.sum() > 500 and floor.sum() > 100  # this camera sees both

    def diff(view, mask):
        return np.abs(view.rgb.astype(int) - plain.rgb)[mask].mean()

    textured = _episode(env, "table_texture").cameras["left_shoulder"]
    draw, record = env.perturbation.table_texture, env.perturbation_record()
    assert set(record) == {"table_texture"} and record["table_texture"]["kind"] == draw.kind
    materials = textures(env.env.unwrapped.scene.actors["table-workspace"])
    assert all(m.base_color_texture is not None and m.normal_texture is None for m in materials)
    assert diff(textured, table) > 10 and diff(textured, floor) < 1
    np.testing.assert_allclose(textured.depth, plain.depth, equal_nan=True)  # the geometry is the plain one's

    backdrop = _episode(env, "background").cameras["left_shoulder"]
    assert set(env.perturbation_record()) == {"background"}
    assert diff(backdrop, floor) > 10 and diff(backdrop, table) < 1
    np.testing.assert_allclose(backdrop.depth, plain.depth, equal_nan=True)
    # the texture is the drawn one: the floor's colours span its two colours' gap, not the grey grid's
    c0, c1 = (np.asarray(c) * 255 for c in env.perturbation.background.colors)
    seen = backdrop.rgb[floor].astype(float)
    assert np.ptp(seen @ (c1 - c0), axis=0) > 0.3 * np.dot(c1 - c0, c1 - c0)
    np.testing.assert_array_equal(_episode(env, None).cameras["left_shoulder"].rgb, plain.rgb)  # rebuilt plain


@pytest.mark.needs_sim
def test_distractors_rest_on_free_table_space_in_view_and_the_seed_decides_them(env):
    from vihe.data.pointcloud import fuse_point_cloud
    from vihe.sim.maniskill import FIXED_CAMERAS, WORKSPACE

    for seed in (SEED, SEED + 1):
        obs = _episode(env, "distractors", seed)
        base, draw, record = env.env.unwrapped, env.perturbation, env.perturbation_record()
        assert len(base.vihe_distractors) == len(draw.distractors) == len(record["distractors"])
        points, _ = fuse_point_cloud(obs, tuple(FIXED_CAMERAS), WORKSPACE)
        for d, actor, entry in zip(draw.distractors, base.vihe_distractors, record["distractors"], strict=True):
            p = _p(actor)
            assert entry["position"] == pytest.approx(list(p), abs=1e-4) and entry["shape"] == d.shape
            assert p[2] == pytest.approx(d.size, abs=1e-6)  # resting on the table top
            for cube in (base.cubeA, base.cubeB):  # clear of the task's cubes (half size 0.02, diagonal 0.028)
                assert np.linalg.norm(p[:2] - _p(cube)[:2]) > d.size + 0.0283 + 0.03
            assert (np.linalg.norm(points - p, axis=1) < d.size + 0.005).sum() > 5  # the cameras see it
        first = record
        env.reset(seed)  # the same seed: the same distractors in the same places
        assert env.perturbation_record() == first


@pytest.mark.needs_sim
def test_depth_noise_on_the_observation_hits_the_fraction_of_valid_pixels(env):
    plain = _episode(env, None)
    noisy = _episode(env, "depth_noise:heavy")
    assert env.perturbation_record() == {"depth_noise": {"fraction": 0.8, "sigma": 0.1}}
    for name, view in noisy.cameras.items():
        before = plain.cameras[name].depth
        valid = np.isfinite(before)
        assert (valid & (view.depth != before)).sum() == round(0.8 * valid.sum()), name
        np.testing.assert_array_equal(view.rgb, plain.cameras[name].rgb)
    # each observation draws new noise; the same seed draws it again
    second = env.observe()
    assert not np.array_equal(second.cameras["front"].depth, noisy.cameras["front"].depth, equal_nan=True)
    again = _episode(env, "depth_noise:heavy")
    np.testing.assert_array_equal(again.cameras["front"].depth, noisy.cameras["front"].depth)


class LooksOnce:
    """A policy that keeps the observations it is shown and has nothing to do."""

    def __init__(self) -> None:
        self.seen = []

    def reset(self):
        pass

    def select_action(self, observation, instruction):
        self.seen.append(observation)


@pytest.mark.needs_sim
def test_the_runner_records_each_episodes_values_and_a_rerun_repeats_them():
    import copy
    import json

    from vihe.sim.maniskill import FIXED_CAMERAS
    from vihe.sim.perturb import draw_episode
    from vihe.sim.runner import EnvRunner

    runs = []
    for _ in range(2):
        policy = LooksOnce()
        report = EnvRunner(["StackCube-v1"], 2, seed=SEED, image_size=64, progress=False, perturb="all").run(policy)
        runs.append((report, policy.seen))
    (report, seen), (again, seen_again) = runs
    json.dumps(report, allow_nan=False)  # JSON-ready as written
    assert report["perturb"] == [str(p) for p in parse_perturbations("all")]  # what was asked for
    applied = tuple(
        p for p in parse_perturbations("all") if p.factor != "object_size"
    )  # StackCube's cubes keep their size
    records = report["tasks"]["StackCube-v1"]["records"]
    for record in records:
        expected = draw_episode(applied, record["seed"], tuple(FIXED_CAMERAS)).record()
        got = copy.deepcopy(record["perturbation"])
        for d, e in zip(got["distractors"], expected["distractors"], strict=True):  # placed in the scene only
            assert len(d.pop("position")) == 3 and e.pop("position") is None
        assert got == expected
    assert records[0]["perturbation"] != records[1]["perturbation"]
    assert [r["perturbation"] for r in again["tasks"]["StackCube-v1"]["records"]] == [
        r["perturbation"] for r in records
    ]
    for a, b in zip(seen, seen_again, strict=True):  # the same images and noisy depths
        np.testing.assert_array_equal(a.cameras["front"].rgb, b.cameras["front"].rgb)
        np.testing.assert_array_equal(a.cameras["front"].depth, b.cameras["front"].depth)


@pytest.mark.needs_sim
def test_the_oracle_runs_its_expert_in_the_perturbed_scene_and_records_it(env):
    from vihe.sim.evaluate import PolicyByName
    from vihe.sim.runner import EnvRunner

    runner = EnvRunner(["StackCube-v1"], 1, seed=SEED, progress=False, perturb="all")
    env.set_perturbations(runner.task_perturbations["StackCube-v1"])
    record = runner.run_episode(env, PolicyByName("oracle")(), SEED, {"seed": SEED})
    assert record["expert_success"] and record["success"]
    assert set(record["perturbation"]) == {p.factor for p in parse_perturbations("all")} - {"object_size"}
    # the episode kept the scene the expert ran in: its distractors where they were placed
    positions = [d["position"] for d in record["perturbation"]["distractors"]]
    assert positions == [pytest.approx(list(_p(a)), abs=0.01) for a in env.env.unwrapped.vihe_distractors]


@pytest.mark.needs_sim
def test_object_size_scales_the_cube_the_task_rests_and_scores_and_a_plain_episode_restores_it():
    import sapien

    from vihe.sim.maniskill_env import ManiSkillEnv

    env = ManiSkillEnv("PushCube-v1", image_size=64)
    try:

        def half_size():
            base = env.env.unwrapped
            body = base.obj._objs[0].find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
            box = np.asarray(body.compute_global_aabb_tight())
            return (box[1, 2] - box[0, 2]) / 2, _p(base.obj)[2], base.cube_half_size

        _episode(env, None)
        plain = half_size()
        assert plain == pytest.approx((0.02, 0.02, 0.02), abs=1e-4)
        _episode(env, "object_size")
        scale = env.perturbation.object_size
        assert env.perturbation_record() == {"object_size": {"scale": round(scale, 5)}} and abs(scale - 1) > 0.01
        # the collision box, where it rests and what the success rule reads: all the scaled size
        assert half_size() == pytest.approx((0.02 * scale,) * 3, abs=1e-4)
        _episode(env, None)
        assert half_size() == pytest.approx(plain, abs=1e-6)
    finally:
        env.close()
