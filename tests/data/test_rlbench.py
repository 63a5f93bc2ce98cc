import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from vihe.data.episodes import find_episodes
from vihe.data.pointcloud import DEFAULT_BOUNDS, fuse_point_cloud
from vihe.data.rlbench import RLBenchEpisode, decode_depth
from vihe.data.safe_pickle import load_pickle
from vihe.errors import EpisodeFormatError, UnsafePickleError

from ..geometry.test_cameras import pyrep_pointcloud


def linked_copy(src: Path, dst: Path) -> Path:
    """An episode folder of symlinks, so single files can be replaced without copying the data."""
    dst.mkdir(parents=True)
    for entry in src.iterdir():
        if entry.is_dir():
            (dst / entry.name).mkdir()
            for f in entry.iterdir():
                (dst / entry.name / f.name).symlink_to(f)
        else:
            (dst / entry.name).symlink_to(entry)
    return dst


def replace(path: Path, data: bytes) -> None:
    path.unlink()
    path.write_bytes(data)


def test_finds_all_episodes(rlbench_data):
    episodes = find_episodes(rlbench_data / "open_drawer")
    assert [e.path.name for e in episodes] == [f"episode{i}" for i in range(6)]
    assert find_episodes(episodes[2].path)[0].path == episodes[2].path


def test_variation_layout(rlbench_data, tmp_path):
    src = rlbench_data / "open_drawer" / "all_variations" / "episodes" / "episode1"
    ep = linked_copy(src, tmp_path / "open_drawer" / "variation1" / "episodes" / "episode7")
    (ep / "variation_number.pkl").unlink()
    found = find_episodes(tmp_path / "open_drawer")
    assert len(found) == 1 and found[0].variation == 1


def test_episode_metadata(episode_dir):
    ep = RLBenchEpisode(episode_dir)
    assert ep.num_frames == 125 == len(os.listdir(episode_dir / "front_rgb"))
    assert ep.cameras == ("front", "left_shoulder", "right_shoulder", "overhead", "wrist")
    assert ep.variation == 2
    assert ep.instructions[0] == "open the top drawer"
    s = ep.states[0]
    assert s.gripper_pose.shape == (7,) and abs(np.linalg.norm(s.gripper_pose[3:]) - 1) < 1e-6
    assert s.gripper_open in (0.0, 1.0)
    cam = ep.camera("front", 0)
    assert cam.intrinsics[0, 0] < 0 and (cam.height, cam.width) == (128, 128)
    assert 0 < cam.near < cam.far


def peract_keypoints(demo, stopping_delta=0.1):
    """PerAct's _keypoint_discovery/_is_stopped, transcribed, on the unpickled observations."""

    def is_stopped(i, obs, stopped_buffer):
        next_is_not_final = i == (len(demo) - 2)
        gripper_state_no_change = i < (len(demo) - 2) and (
            obs.gripper_open == demo[i + 1].gripper_open
            and obs.gripper_open == demo[i - 1].gripper_open
            and demo[i - 2].gripper_open == demo[i - 1].gripper_open
        )
        small_delta = np.allclose(obs.joint_velocities, 0, atol=stopping_delta)
        return stopped_buffer <= 0 and small_delta and (not next_is_not_final) and gripper_state_no_change

    keypoints, prev, buffer = [], demo[0].gripper_open, 0
    for i, obs in enumerate(demo):
        stopped = is_stopped(i, obs, buffer)
        buffer = 4 if stopped else buffer - 1
        if i != 0 and (obs.gripper_open != prev or i == len(demo) - 1 or stopped):
            keypoints.append(i)
        prev = obs.gripper_open
    if len(keypoints) > 1 and (keypoints[-1] - 1) == keypoints[-2]:
        keypoints.pop(-2)
    return keypoints


@pytest.mark.parametrize("delta", [0.1, 0.02, 0.3])
def test_keyframes_match_peract_on_real_episodes(rlbench_data, delta):
    for ep in find_episodes(rlbench_data / "open_drawer"):
        demo = load_pickle(ep.path / "low_dim_obs.pkl")._observations
        assert ep.find_keyframes(stopping_delta=delta) == peract_keypoints(demo, delta)
        assert ep.find_keyframes(delta)[-1] == ep.num_frames - 1


def test_depth_decoding_and_point_cloud_match_pyrep(episode_dir):
    ep = RLBenchEpisode(episode_dir)
    obs = ep.observation(10)
    coded = np.asarray(Image.open(episode_dir / "front_depth" / "10.png").convert("RGB")).astype(np.float64)
    cam = ep.camera("front", 10)
    expected = cam.near + (coded @ [65536, 256, 1]) / (2**24 - 1) * (cam.far - cam.near)
    np.testing.assert_allclose(obs.cameras["front"].depth, expected, rtol=1e-6)
    assert obs.cameras["front"].rgb.dtype == np.uint8

    points, colors = fuse_point_cloud(obs, ("front",), bounds=None)
    ref = pyrep_pointcloud(expected, cam.extrinsics, cam.intrinsics).reshape(-1, 3)
    np.testing.assert_allclose(points, ref, atol=1e-5)
    np.testing.assert_allclose(colors, obs.cameras["front"].rgb.reshape(-1, 3) / 255.0, atol=1e-7)

    fused, fused_colors = fuse_point_cloud(obs)
    lo, hi = np.array(DEFAULT_BOUNDS[:3]), np.array(DEFAULT_BOUNDS[3:])
    assert ((fused >= lo) & (fused <= hi)).all() and len(fused) == len(fused_colors) > 10000
    # The drawer and table lie in the workspace: the front camera keeps a good share of its pixels.
    front_only, _ = fuse_point_cloud(obs, ("front",))
    assert 0.2 < len(front_only) / 128**2 < 1.0


def test_nan_depth_is_dropped_but_all_nan_is_an_error(episode_dir):
    obs = RLBenchEpisode(episode_dir).observation(0, ("front", "wrist"))
    full, _ = fuse_point_cloud(obs, ("front",))
    obs.cameras["front"].depth[:64] = np.nan
    half, _ = fuse_point_cloud(obs, ("front",))
    assert 0 < len(half) < len(full)
    obs.cameras["front"].depth[:] = np.inf
    with pytest.raises(EpisodeFormatError, match="front.*no finite"):
        fuse_point_cloud(obs, ("front",))
    with pytest.raises(EpisodeFormatError, match="overhead.*not in the observation"):
        fuse_point_cloud(obs, ("overhead",))


def test_decode_depth_extremes():
    coded = np.array([[[0, 0, 0], [255, 255, 255]]], dtype=np.uint8)
    np.testing.assert_allclose(decode_depth(coded, 0.5, 2.5), [[0.5, 2.5]])


# --------------------------------------------------------------------------------- bad input
def test_missing_folder_and_pickle(tmp_path):
    with pytest.raises(EpisodeFormatError, match="not found"):
        RLBenchEpisode(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(EpisodeFormatError, match="low_dim_obs.pkl"):
        RLBenchEpisode(tmp_path / "empty")
    with pytest.raises(EpisodeFormatError, match="no episodes found"):
        find_episodes(tmp_path / "empty")


def test_truncated_png(episode_dir, tmp_path):
    ep_dir = linked_copy(episode_dir, tmp_path / "episode0")
    target = ep_dir / "front_depth" / "3.png"
    replace(target, (episode_dir / "front_depth" / "3.png").read_bytes()[:200])
    ep = RLBenchEpisode(ep_dir)
    with pytest.raises(EpisodeFormatError, match=r"front_depth/3\.png"):
        ep.depth("front", 3)
    ep.depth("front", 4)  # the others still read


def test_image_size_mismatch(episode_dir, tmp_path):
    ep_dir = linked_copy(episode_dir, tmp_path / "episode0")
    target = ep_dir / "wrist_depth" / "0.png"
    target.unlink()
    Image.new("RGB", (64, 64)).save(target)
    with pytest.raises(EpisodeFormatError, match=r"wrist_depth/0\.png.*does not match"):
        RLBenchEpisode(ep_dir).observation(0)


def test_unknown_camera_and_frame(episode_dir):
    ep = RLBenchEpisode(episode_dir)
    with pytest.raises(EpisodeFormatError, match="unknown camera 'nose'"):
        ep.rgb("nose", 0)
    with pytest.raises(EpisodeFormatError, match="frame 999 out of range"):
        ep.rgb("front", 999)


class Exploit:
    def __reduce__(self):
        return (os.system, ("touch PWNED",))


def test_malicious_pickle_is_refused_and_not_run(episode_dir, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ep_dir = linked_copy(episode_dir, tmp_path / "episode0")
    replace(ep_dir / "low_dim_obs.pkl", pickle.dumps([Exploit()]))
    with pytest.raises(UnsafePickleError, match=r"low_dim_obs\.pkl.*(posix|os)\.system"):
        _ = RLBenchEpisode(ep_dir).num_frames
    assert not (tmp_path / "PWNED").exists()
    replace(ep_dir / "variation_descriptions.pkl", pickle.dumps(shutil.rmtree))
    with pytest.raises(UnsafePickleError, match="shutil.rmtree"):
        _ = RLBenchEpisode(ep_dir).instructions


def test_corrupt_pickle(episode_dir, tmp_path):
    ep_dir = linked_copy(episode_dir, tmp_path / "episode0")
    replace(ep_dir / "low_dim_obs.pkl", (episode_dir / "low_dim_obs.pkl").read_bytes()[:1000])
    with pytest.raises(EpisodeFormatError, match="cannot read the pickle"):
        _ = RLBenchEpisode(ep_dir).states
