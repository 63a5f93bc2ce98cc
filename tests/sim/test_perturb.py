"""``--perturb``'s factors without the simulator: parsing, the values an episode's seed draws,
depth noise on arrays, free table spots, and the errors the runner and the CLI give."""

from __future__ import annotations

import numpy as np
import pytest

from vihe.errors import ConfigError
from vihe.sim.perturb import (
    CAMERA_EULER_RAD,
    CAMERA_POSITION_M,
    DEPTH_NOISE_LEVELS,
    FACTORS,
    STRIPE_DIRECTIONS,
    TEXTURE_KINDS,
    Perturbation,
    Texture,
    add_depth_noise,
    draw_episode,
    euler_xyz_to_matrix,
    free_spot,
    parse_perturbations,
)

CAMERAS = ("front", "left_shoulder", "right_shoulder", "overhead")


def test_parse_orders_factors_gives_default_levels_and_all():
    parsed = parse_perturbations("depth_noise:heavy,camera_pose")
    assert [str(p) for p in parsed] == ["camera_pose", "depth_noise:heavy"]
    assert parse_perturbations(["table_color", "depth_noise"])[0] == Perturbation("depth_noise", "mid")
    assert [p.factor for p in parse_perturbations("all")] == list(FACTORS)
    assert parse_perturbations(None) == () == parse_perturbations("")
    assert DEPTH_NOISE_LEVELS == {"light": (0.2, 0.05), "mid": (0.5, 0.1), "heavy": (0.8, 0.1)}


@pytest.mark.parametrize(
    "text, message",
    [
        ("camera_pose,fog", "unknown factor 'fog'; known: camera_pose, depth_noise, table_color"),
        ("depth_noise:extreme", "depth_noise level 'extreme'; known: light, mid, heavy"),
        ("light:mid", "light has no levels"),
        ("light,light", "light given twice"),
        ("all,light", "'all' goes alone"),
    ],
)
def test_parse_refuses_bad_factors_naming_the_known_ones(text, message):
    with pytest.raises(ConfigError, match=message):
        parse_perturbations(text)


def test_depth_noise_hits_the_stated_fraction_of_valid_pixels_with_the_stated_sigma():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 1.5, (300, 300)).astype(np.float32)
    depth[:100] = np.nan  # no reading: never touched
    valid = np.isfinite(depth)
    depth_range = float(depth[valid].max() - depth[valid].min())
    for fraction, sigma in DEPTH_NOISE_LEVELS.values():
        noisy = add_depth_noise(depth, fraction, sigma, np.random.default_rng(1))
        assert np.isnan(noisy[:100]).all()
        changed = valid & (noisy != depth)  # a pushed-to-NaN pixel changed too (NaN != x)
        assert changed.sum() == round(fraction * valid.sum())
        diff = (noisy - depth)[changed]
        scale = sigma * depth_range
        assert abs(diff.std() / scale - 1) < 0.03 and abs(diff.mean()) < 5 * scale / np.sqrt(diff.size)  # zero mean
    # same generator state -> same noise; the input is left as it was
    before = depth.copy()
    a = add_depth_noise(depth, 0.5, 0.1, np.random.default_rng(7))
    b = add_depth_noise(depth, 0.5, 0.1, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(depth, before)


def test_depth_pushed_below_zero_reads_nothing():
    depth = np.array([[0.01, 0.02], [5.0, np.nan]], dtype=np.float32)  # range ~5 m: sigma 0.5 m
    noisy = add_depth_noise(depth, 1.0, 0.1, np.random.default_rng(3))
    assert np.all(np.isnan(noisy) | (noisy > 0))


def test_the_seed_decides_every_value_each_factor_on_its_own_stream():
    all_factors = parse_perturbations("all")
    a, b = draw_episode(all_factors, 5, CAMERAS), draw_episode(all_factors, 5, CAMERAS)
    assert a.record() == b.record()
    assert draw_episode(all_factors, 6, CAMERAS).record() != a.record()
    # a factor's values do not depend on which other factors are on
    alone = draw_episode(parse_perturbations("table_color"), 5, CAMERAS)
    assert alone.table_color == a.table_color and alone.camera_pose is None and alone.record().keys() == {"table_color"}
    cams = draw_episode(parse_perturbations("camera_pose"), 5, CAMERAS)
    np.testing.assert_array_equal(cams.camera_pose["front"][0], a.camera_pose["front"][0])
    # the depth noise stream continues over observations, and restarts with the episode
    depth = np.linspace(0.5, 1.5, 400, dtype=np.float32).reshape(20, 20)
    first, second = a.noisy_depth(depth), a.noisy_depth(depth)
    assert not np.array_equal(first, second)
    np.testing.assert_array_equal(first, b.noisy_depth(depth))


def test_drawn_values_stay_in_their_ranges():
    for seed in range(200):
        d = draw_episode(parse_perturbations("all"), seed, CAMERAS)
        assert set(d.camera_pose) == set(CAMERAS)
        for dp, de in d.camera_pose.values():
            assert np.all(np.abs(dp) <= CAMERA_POSITION_M) and np.all(np.abs(de) <= CAMERA_EULER_RAD)
        for rgb in (d.table_color, d.object_color, d.receiver_color):
            assert len(rgb) == 3 and all(0.25 <= v <= 1.0 for v in rgb)
        ambient, directional, scale = d.light
        assert np.all((ambient >= 0) & (ambient <= 0.5)) and np.all((directional >= 0) & (directional <= 0.5))
        assert 0.5 <= scale <= 1.5 and all(0.5 <= s <= 1.5 for s in d.physics)
        assert 1 <= len(d.distractors) <= 2
        assert all(x.shape in ("cube", "sphere") and 0.015 <= x.size <= 0.025 for x in d.distractors)
        assert d.depth_noise == (0.5, 0.1) and 0.75 <= d.object_size <= 1.25
        for t in (d.table_texture, d.background):
            assert (
                t.kind in TEXTURE_KINDS and 2 <= t.cells <= 12 and t.cells % 2 == 0 and t.direction in STRIPE_DIRECTIONS
            )
            assert all(0 <= v <= 1 for c in t.colors for v in c)
    counts = {len(draw_episode(parse_perturbations("distractors"), s, CAMERAS).distractors) for s in range(50)}
    assert counts == {1, 2}


def test_euler_angles_turn_about_the_axes_in_order():
    a, b, c = 0.3, -0.2, 0.1
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    np.testing.assert_allclose(euler_xyz_to_matrix([a, 0, 0]), rx, atol=1e-12)
    np.testing.assert_allclose(euler_xyz_to_matrix([a, b, c]), rx @ ry @ rz, atol=1e-12)


def test_free_spot_keeps_the_gap_to_every_footprint():
    box = (np.array([-0.05, -0.05]), np.array([0.05, 0.05]))
    rng = np.random.default_rng(0)
    for _ in range(100):
        xy = free_spot(rng, 0.02, [box], ((-0.2, 0.2), (-0.2, 0.2)), gap=0.03)
        outside = np.maximum(0.0, np.maximum(box[0] - xy, xy - box[1]))
        assert np.linalg.norm(outside) >= 0.05 - 1e-12
    # no room: a footprint covering the whole region
    assert (
        free_spot(rng, 0.02, [(np.array([-1.0, -1.0]), np.array([1.0, 1.0]))], ((-0.2, 0.2), (-0.2, 0.2)), 0.03) is None
    )


def test_the_runner_refuses_perturbations_before_anything_runs():
    from vihe.sim.reach import PointReachEnv
    from vihe.sim.runner import EnvRunner

    with pytest.raises(ConfigError, match="unknown factor 'fog'"):
        EnvRunner(["PickCube-v1"], 1, perturb="fog")
    with pytest.raises(ConfigError, match="PointReachEnv has no perturbations"):
        EnvRunner(["PointReach-v0"], 1, env_class=PointReachEnv, perturb="camera_pose")
    with pytest.raises(ConfigError, match="names its cube by colour"):
        EnvRunner(["PickColorCube-v1"], 1, perturb="object_color")
    with pytest.raises(ConfigError, match="PullCubeTool-v1 has no receiving object"):
        EnvRunner(["PullCubeTool-v1"], 1, perturb="receiver_color")
    assert EnvRunner(["PointReach-v0"], 1, env_class=PointReachEnv).task_perturbations == {"PointReach-v0": ()}
    with pytest.raises(ConfigError, match="PointReach-v0 takes none"):
        EnvRunner(["PointReach-v0"], 1, env_class=PointReachEnv, perturb="all")


def test_all_is_every_factor_each_task_can_take():
    from vihe.sim.runner import EnvRunner

    runner = EnvRunner(["StackCube-v1", "PullCubeTool-v1", "PickColorCube-v1"], 1, perturb=" all,")
    factors = {task: [p.factor for p in ps] for task, ps in runner.task_perturbations.items()}
    assert factors["StackCube-v1"] == [f for f in FACTORS if f != "object_size"]
    assert factors["PullCubeTool-v1"] == [f for f in FACTORS if f not in ("receiver_color", "object_size")]
    assert [p.factor for p in EnvRunner(["PushCube-v1"], 1, perturb="all").task_perturbations["PushCube-v1"]] == list(
        FACTORS
    )
    with pytest.raises(ConfigError, match="object_size: applies to PickCube-v1, PushCube-v1, PullCube-v1 only"):
        EnvRunner(["StackCube-v1"], 1, perturb="object_size")
    assert factors["PickColorCube-v1"] == [
        "camera_pose", "depth_noise", "table_color", "light", "table_texture", "background"
    ]  # fmt: skip


def test_cli_bad_perturb_exits_2_naming_the_factor(capsys):
    from vihe.cli import main

    argv = ["sim", "eval", "--policy", "oracle", "--tasks", "PickCube-v1", "--episodes", "1", "--workers", "1"]
    assert main([*argv, "--perturb", "camera_pose,fog"]) == 2
    err = capsys.readouterr().err
    assert "unknown factor 'fog'" in err and "depth_noise" in err and "Traceback" not in err
    assert main([*argv, "--perturb", "depth_noise:extreme"]) == 2
    assert "known: light, mid, heavy" in capsys.readouterr().err


BLACK, WHITE = (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)


def test_checker_and_stripe_textures_alternate_their_two_colours_by_cell():
    checker = Texture("checker", (BLACK, (1.0, 0.5, 0.0)), cells=4).image(64)
    assert checker.shape == (64, 64, 3) and checker.dtype == np.uint8
    # 16 px cells: (row 0, col 0) first colour, (row 0, col 16) second, (16, 16) first again
    assert checker[0, 0].tolist() == [0, 0, 0] and checker[0, 16].tolist() == [255, 128, 0]
    assert checker[16, 16].tolist() == [0, 0, 0] and checker[47, 20].tolist() == [255, 128, 0]
    vertical = Texture("stripes", (BLACK, WHITE), cells=4, direction=(1, 0)).image(64)
    np.testing.assert_array_equal(vertical[0], vertical[63])  # stripes along the rows: every row the same
    assert vertical[0, 15].tolist() == [0, 0, 0] and vertical[0, 16].tolist() == [255, 255, 255]
    horizontal = Texture("stripes", (BLACK, WHITE), cells=4, direction=(0, 1)).image(64)
    np.testing.assert_array_equal(horizontal, vertical.transpose(1, 0, 2))
    diagonal = Texture("stripes", (BLACK, WHITE), cells=4, direction=(1, 1)).image(64)
    assert diagonal[0, 14].tolist() == [0, 0, 0] and diagonal[1, 15].tolist() == [255, 255, 255]  # x + y crosses 1 cell
    assert diagonal[8, 8].tolist() == [255, 255, 255]  # (0.53 + 0.53) cells: the second stripe


def test_every_drawn_texture_tiles_without_a_seam():
    rng = np.random.default_rng(0)
    for kind in TEXTURE_KINDS:
        for direction in STRIPE_DIRECTIONS:
            texture = Texture(kind, ((0.1, 0.2, 0.3), (0.9, 0.8, 0.7)), 6, direction, int(rng.integers(99)))
            image = texture.image(60).astype(int)  # 10 px cells
            if kind != "noise":  # periodic: the same pattern over twice the cells is the tile repeated
                twice = Texture(kind, texture.colors, 12, direction, texture.seed).image(120).astype(int)
                np.testing.assert_array_equal(twice, np.tile(image, (2, 2, 1)))
            else:  # smooth across the edges: a step over the seam is like a step inside
                inside = max(np.abs(np.diff(image, axis=0)).max(), np.abs(np.diff(image, axis=1)).max())
                assert np.abs(image[0] - image[-1]).max() <= 2 * inside
                assert np.abs(image[:, 0] - image[:, -1]).max() <= 2 * inside


def test_noise_texture_is_its_seeds_grid_interpolated_between_the_colours():
    texture = Texture("noise", (BLACK, WHITE), cells=2, seed=7)
    image = texture.image(4).astype(float) / 255  # pixel centres at 0.25, 0.75, 1.25, 1.75 cells
    grid = np.pad(np.random.default_rng(7).uniform(0, 1, (2, 2)), ((0, 1), (0, 1)), mode="wrap")

    def bilinear(x, y):
        x0, y0 = int(x), int(y)
        fx, fy = x - x0, y - y0
        return (
            grid[y0, x0] * (1 - fx) * (1 - fy) + grid[y0, x0 + 1] * fx * (1 - fy)
            + grid[y0 + 1, x0] * (1 - fx) * fy + grid[y0 + 1, x0 + 1] * fx * fy
        )  # fmt: skip

    for row, y in enumerate((0.25, 0.75, 1.25, 1.75)):
        for col, x in enumerate((0.25, 0.75, 1.25, 1.75)):
            assert image[row, col] == pytest.approx([bilinear(x, y)] * 3, abs=1 / 255)
    np.testing.assert_array_equal(texture.image(4), Texture("noise", (BLACK, WHITE), 2, seed=7).image(4))
    assert not np.array_equal(texture.image(4), Texture("noise", (BLACK, WHITE), 2, seed=8).image(4))


def test_a_texture_record_says_everything_that_makes_its_image():
    d = draw_episode(parse_perturbations("table_texture,background"), 11, CAMERAS)
    record = d.record()
    assert set(record) == {"table_texture", "background"}
    for name in record:
        r = record[name]
        again = Texture(r["kind"], tuple(tuple(c) for c in r["colors"]), r["cells"], tuple(r["direction"]), r["seed"])
        np.testing.assert_allclose(
            again.image(32).astype(int), getattr(d, name).image(32).astype(int), atol=1
        )  # the record rounds to 1e-5
    assert d.table_texture != d.background  # each factor on its own stream
    with pytest.raises(ConfigError, match="unknown kind 'waves'"):
        Texture("waves", (BLACK, WHITE), 2).image(8)
