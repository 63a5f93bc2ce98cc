"""``dense_points`` / ``drop_outliers``: exactly the brute-force neighbourhood count, surfaces kept
and flying points dropped, and the same filter in the training cache and in the policy's processor."""

from __future__ import annotations

import numpy as np
import pytest

from vihe.data.pointcloud import dense_points, drop_outliers, median_depth


def brute_force(points: np.ndarray, voxel: float, min_points: int) -> np.ndarray:
    """Per point, the points whose voxel index is within one of its own on every axis, counted one by one."""
    cells = np.floor(points / voxel).astype(int)
    return np.array([(np.abs(cells - c).max(1) <= 1).sum() >= min_points for c in cells], dtype=bool)


@pytest.mark.parametrize("seed", range(5))
def test_dense_points_is_the_brute_force_count(seed):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.1, 0.1, (400, 3))
    points[:50] = np.round(points[:50] / 0.02) * 0.02  # on voxel boundaries exactly
    for voxel, k in ((0.01, 2), (0.02, 4), (0.05, 20)):
        np.testing.assert_array_equal(dense_points(points, voxel, k), brute_force(points, voxel, k))
        single = points.astype(np.float32)  # the processor's and the cache's clouds: float32 alike
        np.testing.assert_array_equal(dense_points(single, voxel, k), brute_force(single.astype(np.float64), voxel, k))
    assert dense_points(np.zeros((0, 3)), 0.01, 1).shape == (0,)
    with pytest.raises(ValueError, match="finite"):
        dense_points(np.array([[0.0, 0.0, np.nan]]), 0.01, 1)
    with pytest.raises(ValueError, match="overflow"):
        dense_points(np.array([[0.0, 0.0, 0.0], [1e5, 1e5, 1e5]]), 1e-4, 1)


def test_a_surface_stays_and_noise_flung_off_it_goes():
    rng = np.random.default_rng(0)
    g = np.arange(0, 0.3, 0.004)
    table = np.stack([*np.meshgrid(g, g), np.zeros((len(g), len(g)))], -1).reshape(-1, 3)  # 4 mm spacing
    flung = table[rng.choice(len(table), 2000, replace=False)] + rng.normal(0, 0.1, (2000, 3))  # sigma 10 cm
    points = np.concatenate([table, flung]).astype(np.float32)
    colors = np.zeros_like(points)
    kept, _ = drop_outliers(points, colors, 0.01, 4)
    on_table = np.abs(kept[:, 2]) < 0.005
    assert on_table.sum() >= 0.99 * len(table)  # the surface, edges included
    far = np.abs(flung[:, 2]) > 0.03  # noise more than 3 cm off the surface: beyond any surface's neighbourhood
    assert (np.abs(kept[:, 2]) > 0.03).sum() < 0.05 * far.sum()  # at most a twentieth of it survives
    same, _ = drop_outliers(points, colors, 0.0, 4)
    assert same is points  # off: as it is


def test_the_config_refuses_bad_filter_settings():
    from vihe.errors import ConfigError
    from vihe.policies.vihe.configuration import load_config

    for bad in ("-0.01", "1e-6"):  # (nan is no number to --set at all)
        with pytest.raises(ConfigError, match="data.outlier_voxel: expected 0 .off. or at least 1e-4"):
            load_config("cpu-small", [f"data.outlier_voxel={bad}"])
    with pytest.raises(ConfigError, match="data.outlier_min_points: expected >= 1"):
        load_config("cpu-small", ["data.outlier_min_points=0"])
    for bad in ("4", "17", "-1"):
        with pytest.raises(ConfigError, match="data.depth_median: expected an odd window from 3 to 15"):
            load_config("cpu-small", [f"data.depth_median={bad}"])


def test_median_depth_is_the_windows_median_of_valid_pixels():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 1.5, (9, 11)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = np.nan
    for size in (3, 5):
        r, out = size // 2, median_depth(depth, size)
        for i in range(depth.shape[0]):
            for j in range(depth.shape[1]):
                if np.isnan(depth[i, j]):
                    assert np.isnan(out[i, j])  # no reading stays no reading
                    continue
                window = depth[max(0, i - r) : i + r + 1, max(0, j - r) : j + r + 1]
                values = sorted(window[np.isfinite(window)])
                assert out[i, j] == values[(len(values) - 1) // 2], (size, i, j)  # the lower median: a depth seen
    assert median_depth(depth, 1) is not depth and np.array_equal(median_depth(depth, 1), depth, equal_nan=True)
    # an edge beside a hole: two sides in equal number give one of them, never their mean
    edge = np.array([[1.0, 1.0, np.nan, 2.0, 2.0]] * 3, np.float32)
    assert set(np.unique(median_depth(edge, 3)[np.isfinite(edge)])) <= {1.0, 2.0}
    with_inf = depth.copy()
    with_inf[0, 0] = np.inf
    np.testing.assert_array_equal(
        median_depth(with_inf, 3)[1:, 1:], median_depth(np.where(np.isinf(with_inf), np.nan, with_inf), 3)[1:, 1:]
    )
    with pytest.raises(ValueError, match="odd"):
        median_depth(depth, 4)


def test_median_depth_undoes_noise_on_a_minority_of_pixels_and_keeps_an_edge():
    rng = np.random.default_rng(1)
    clean = np.full((64, 64), 1.0, np.float32)
    clean[:, 32:] = 0.8  # a step: a box's face in front of the table
    noisy = clean.copy()
    hit = rng.random(clean.shape) < 0.3
    noisy[hit] += rng.normal(0, 0.2, hit.sum()).astype(np.float32)
    out = median_depth(noisy, 5)
    assert np.mean(np.abs(out - clean) > 0.01) < 0.05 < np.mean(np.abs(noisy - clean) > 0.01)
    np.testing.assert_array_equal(median_depth(clean, 5), clean)  # a clean step stays where it is


def test_the_processor_and_the_cache_filter_alike(episode_dir, tmp_path):
    from vihe.data.episodes import open_episode
    from vihe.data.samples import cache_episodes
    from vihe.policies.vihe.configuration import load_config
    from vihe.policies.vihe.processor_vihe import VIHEProcessor

    on = load_config("cpu-small", ["data.outlier_voxel=0.01", "data.outlier_min_points=6", "data.depth_median=3"])
    off = load_config("cpu-small")
    episode = open_episode(episode_dir)
    common = {"cameras": on.data.cameras, "bounds": on.workspace, "frame_stride": 0, "progress": False}
    (plain,) = cache_episodes([episode_dir], cache_dir=tmp_path, **common)
    (filtered,) = cache_episodes([episode_dir], cache_dir=tmp_path, outliers=(0.01, 6), depth_median=3, **common)
    assert plain.path != filtered.path  # its own cache entry; the plain one keeps its old key:
    from vihe.data.samples import _cache_key

    before_filters = {"cameras": list(on.data.cameras), "bounds": list(on.workspace), "frame_stride": 0,
                      "stopping_delta": 0.1, "stopped_buffer": 4, "keyframes_only": False}  # fmt: skip
    assert plain.path.name == _cache_key(episode, before_filters)
    frame = filtered.samples[0]["frame"]
    observation = episode.observation(frame, cameras=on.data.cameras)
    for config, cached in ((on, filtered), (off, plain)):
        inputs = VIHEProcessor(config).preprocess(observation, "open the drawer", 0, "cpu")
        np.testing.assert_allclose(inputs.points[0].numpy(), cached.cloud(0)[0], atol=1e-6)
    assert len(filtered.cloud(0)[0]) < len(plain.cloud(0)[0])
