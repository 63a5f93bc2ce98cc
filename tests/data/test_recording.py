"""Recording your own episodes: the frame-by-frame writer, keyframes marked or found, and the
RLBench import that gives the same clouds and actions as its source."""

from __future__ import annotations

import numpy as np
import pytest

from vihe.data.convert import import_rlbench
from vihe.data.episodes import open_episode
from vihe.data.native import NativeEpisode
from vihe.data.pointcloud import DEFAULT_BOUNDS, DEFAULT_CAMERAS, fuse_point_cloud
from vihe.data.recording import EpisodeWriter
from vihe.data.rlbench import RLBenchEpisode
from vihe.errors import EpisodeFormatError


def test_import_rlbench_gives_the_same_clouds_keyframes_and_actions(episode_dir, tmp_path):
    source = RLBenchEpisode(episode_dir)
    (path,) = import_rlbench(episode_dir, tmp_path / "native", frame_stride=10, progress=False)
    native = open_episode(path)
    assert isinstance(native, NativeEpisode) and native.keyframes == source.keyframes
    assert native.instructions == source.instructions and native.variation == (source.variation or 0)
    for k in native.keyframes:  # the actions: the gripper at each keyframe
        np.testing.assert_array_equal(native.states[k].gripper_pose, source.states[k].gripper_pose)
        assert native.states[k].gripper_open == source.states[k].gripper_open
    for frame in (0, native.keyframes[0]):
        assert native.has_images(frame)
        a = fuse_point_cloud(native.observation(frame), DEFAULT_CAMERAS, DEFAULT_BOUNDS)
        b = fuse_point_cloud(source.observation(frame), DEFAULT_CAMERAS, DEFAULT_BOUNDS)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    assert not native.has_images(1)  # stride 10: only the sample starts have images
    with pytest.raises(EpisodeFormatError, match="no RLBench episodes"):
        import_rlbench(path, tmp_path / "again", progress=False)


def test_the_writer_marks_or_finds_keyframes_and_never_leaves_half_an_episode(episode_dir, tmp_path):
    source = RLBenchEpisode(episode_dir)
    views = source.observation(0, cameras=("front",)).cameras

    def record(path, marked=(), velocities=True, fail_at=None):
        with EpisodeWriter(path, task="open_drawer", instructions=["open the drawer"], workspace=DEFAULT_BOUNDS) as w:
            for t, s in enumerate(source.states):
                if t == fail_at:
                    raise RuntimeError("the robot stopped")
                w.add_frame(
                    s.gripper_pose,
                    s.gripper_open,
                    views if t % 20 == 0 else None,
                    joint_velocities=s.joint_velocities if velocities else None,
                    keyframe=t in marked,
                )
        return NativeEpisode(path)

    assert record(tmp_path / "found").keyframes == source.keyframes  # the same heuristic, same thresholds
    marked = record(tmp_path / "marked", marked=(5, 40, 60), velocities=False)
    assert marked.keyframes == [5, 40, 60] and marked.settings == {"workspace": list(DEFAULT_BOUNDS)}
    with pytest.raises(EpisodeFormatError, match="no keyframe marked and joint_velocities missing"):
        record(tmp_path / "neither", velocities=False)
    with pytest.raises(RuntimeError, match="the robot stopped"):
        record(tmp_path / "crashed", fail_at=30)
    assert not (tmp_path / "crashed").exists() and not (tmp_path / "neither").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["found", "marked"]  # no temporary folder left


def test_import_command_errors_are_clear(tmp_path, capsys):
    from vihe.cli import main

    assert main(["import", "rlbench", str(tmp_path / "nowhere"), str(tmp_path / "out")]) == 2
    assert "no such file or folder" in capsys.readouterr().err
