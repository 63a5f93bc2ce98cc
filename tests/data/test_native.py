"""vihe's native episode format: written atomically, read through the RLBench interface, cached."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vihe.data.episodes import episode_keyframes, find_episodes, open_episode
from vihe.data.native import NativeEpisode
from vihe.data.pointcloud import DEFAULT_BOUNDS, DEFAULT_CAMERAS
from vihe.data.recording import write_episode
from vihe.data.rlbench import RLBenchEpisode
from vihe.data.samples import cache_episodes, episode_samples
from vihe.errors import EpisodeFormatError


def _convert(source: RLBenchEpisode, target, stride=40, settings=None):
    """A native copy of an RLBench episode with images at the sample start frames only."""
    keyframes = source.keyframes
    starts = sorted({s.frame for s in episode_samples(keyframes, source.num_frames, stride)})
    frames = {
        "gripper_pose": [s.gripper_pose for s in source.states],
        "gripper_open": [s.gripper_open for s in source.states],
        "gripper_joint_positions": [s.gripper_joint_positions for s in source.states],
        "joint_positions": [s.joint_positions for s in source.states],
        "joint_velocities": [s.joint_velocities for s in source.states],
        "ignore_collisions": [s.ignore_collisions for s in source.states],
    }
    observations = {f: source.observation(f, cameras=DEFAULT_CAMERAS) for f in starts}
    return write_episode(
        target,
        task="open_drawer",
        seed=7,
        instructions=source.instructions,
        frames=frames,
        keyframes=keyframes,
        observations=observations,
        variation=source.variation or 0,
        settings=settings,
    ), starts


def test_native_episode_reads_like_its_rlbench_source(episode_dir, tmp_path):
    source = RLBenchEpisode(episode_dir)
    path, starts = _convert(source, tmp_path / "task" / "episodes" / "episode3")
    native = open_episode(path)
    assert isinstance(native, NativeEpisode) and native.num_frames == source.num_frames
    assert native.keyframes == source.keyframes and native.instructions == source.instructions
    # Thresholds apply where a format finds its keyframes (RLBench); a native episode keeps the
    # ones recorded with it, whatever the thresholds.
    assert episode_keyframes(source, 0.02) == source.find_keyframes(0.02) != source.keyframes
    assert episode_keyframes(native, 0.02) == native.keyframes
    frame = starts[1]
    a, b = native.observation(frame), source.observation(frame, cameras=DEFAULT_CAMERAS)
    for name in DEFAULT_CAMERAS:
        np.testing.assert_array_equal(a.cameras[name].rgb, b.cameras[name].rgb)
        np.testing.assert_array_equal(a.cameras[name].depth, b.cameras[name].depth)
        np.testing.assert_allclose(a.cameras[name].camera.extrinsics, b.cameras[name].camera.extrinsics)
    np.testing.assert_allclose(a.gripper_pose, b.gripper_pose)
    with pytest.raises(EpisodeFormatError, match="has no images"):
        native.observation(1)
    # The training cache reads it and gives the same samples as the source (at the rendered starts).
    (n,) = cache_episodes(
        [path],
        cameras=DEFAULT_CAMERAS,
        bounds=DEFAULT_BOUNDS,
        frame_stride=40,
        cache_dir=tmp_path / "c",
        progress=False,
    )
    (r,) = cache_episodes(
        [episode_dir],
        cameras=DEFAULT_CAMERAS,
        bounds=DEFAULT_BOUNDS,
        frame_stride=40,
        cache_dir=tmp_path / "c",
        progress=False,
    )
    assert [s["frame"] for s in n.samples] == [s["frame"] for s in r.samples] == starts
    for i in range(len(n)):
        np.testing.assert_array_equal(n.cloud(i)[0], r.cloud(i)[0])
        assert n.samples[i]["pose"] == r.samples[i]["pose"] and n.samples[i]["collision"] == r.samples[i]["collision"]
    # A finer stride than was rendered keeps only the frames that have images.
    (fine,) = cache_episodes(
        [path],
        cameras=DEFAULT_CAMERAS,
        bounds=DEFAULT_BOUNDS,
        frame_stride=10,
        cache_dir=tmp_path / "c",
        progress=False,
    )
    assert [s["frame"] for s in fine.samples] == starts
    # Both formats side by side are found.
    assert [type(e).__name__ for e in find_episodes(tmp_path / "task")] == ["NativeEpisode"]


def test_native_episode_errors_name_the_problem(tmp_path):
    folder = tmp_path / "episode0"
    folder.mkdir()
    with pytest.raises(EpisodeFormatError, match="neither low_dim_obs.pkl"):
        open_episode(folder)
    (folder / "episode.json").write_text("{broken")
    with pytest.raises(EpisodeFormatError, match="not valid JSON"):
        _ = NativeEpisode(folder).states
    (folder / "episode.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(EpisodeFormatError, match="format 'other'"):
        _ = NativeEpisode(folder).states
    (folder / "episode.json").write_text(json.dumps({"format": "vihe-episode", "version": 2}))
    with pytest.raises(EpisodeFormatError, match=r"episode\.json: version 2; this vihe reads versions 1\.\.1"):
        _ = NativeEpisode(folder).states
    with pytest.raises(EpisodeFormatError, match="no rendered observation"):
        write_episode(
            tmp_path / "e",
            task="t",
            seed=0,
            instructions=["x"],
            keyframes=[1],
            observations={},
            frames={
                k: [0]
                for k in (
                    "gripper_pose",
                    "gripper_open",
                    "gripper_joint_positions",
                    "joint_positions",
                    "joint_velocities",
                    "ignore_collisions",
                )
            },
        )
    assert not (tmp_path / "e").exists()


def test_episodes_declare_their_scene_settings_and_training_applies_them(episode_dir, tmp_path):
    import shutil

    from vihe.data.episodes import declared_settings
    from vihe.errors import ConfigError
    from vihe.training.loop import load_training_config

    scene = {"workspace": [-0.45, -0.5, -0.05, 0.55, 0.5, 0.95], "data.cameras": ["front", "wrist"]}
    path, _ = _convert(RLBenchEpisode(episode_dir), tmp_path / "a" / "episode0", stride=1000, settings=scene)
    shutil.copytree(path, tmp_path / "a" / "episode1")
    assert declared_settings([episode_dir]) == []  # RLBench episodes declare nothing
    assert NativeEpisode(tmp_path / "a" / "episode0").settings == scene
    run_config, declared = load_training_config("cpu-small", [tmp_path / "a"], ['data.cameras=["front"]'])
    config = run_config.policy
    assert list(config.workspace) == scene["workspace"] and list(config.data.cameras) == ["front"]  # --set wins
    assert declared == [f"{k}={json.dumps(v)}" for k, v in scene.items()]
    other = shutil.copytree(path, tmp_path / "b" / "episode0") / "episode.json"
    other.write_text(
        json.dumps({**json.loads(other.read_text()), "settings": {**scene, "workspace": [0, 0, 0, 1, 1, 1]}})
    )
    with pytest.raises(ConfigError, match=r"workspace: the episodes disagree .*episode0 declares \[0, 0, 0, 1, 1, 1\]"):
        declared_settings([tmp_path / "a", tmp_path / "b"])


def test_both_formats_share_the_episode_base(episode_dir, tmp_path):
    """What the base gives both readers: the folder checks, the marker, repr, settings, frame
    count and the summary's common keys, read the same from an RLBench episode and its copy."""
    from vihe.data.episodes import Episode

    source = RLBenchEpisode(episode_dir)
    path, _ = _convert(source, tmp_path / "n" / "episode0", stride=1000)
    expected = {
        "path": None,
        "frames": 125,
        "keyframes": source.keyframes,
        "instructions": source.instructions,
        "variation": 2,
    }
    for episode, marker, kind in (
        (source, "low_dim_obs.pkl", "an RLBench episode folder"),
        (NativeEpisode(path), "episode.json", "a vihe episode folder"),
    ):
        cls = type(episode)
        assert isinstance(episode, Episode) and repr(episode) == f"{cls.__name__}({str(episode.path)!r})"
        assert episode.marker_file == episode.path / marker and episode.marker_file.is_file()
        assert episode.settings == {} and episode.num_frames == 125
        summary = episode.describe()
        assert {k: summary[k] for k in expected} == {**expected, "path": str(episode.path)}
        with pytest.raises(EpisodeFormatError, match="nowhere: episode folder not found"):
            cls(tmp_path / "nowhere")
        with pytest.raises(EpisodeFormatError, match=f"n: no {marker}; not {kind}"):
            cls(tmp_path / "n")
