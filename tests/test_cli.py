import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from vihe.cli import main
from vihe.data.pointcloud import DEFAULT_CAMERAS
from vihe.data.rlbench import RLBenchEpisode


def test_inspect_episode_json(episode_dir, capsys):
    assert main(["inspect", str(episode_dir), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 125
    assert info["keyframes"] == RLBenchEpisode(episode_dir).keyframes
    assert info["instructions"][0] == "open the top drawer" and info["variation"] == 2
    front = info["cameras"]["front"]
    assert np.array(front["intrinsics"]).shape == (3, 3) and np.array(front["extrinsics"]).shape == (4, 4)
    assert front["near"] < front["far"]


def test_inspect_task_table_and_json(rlbench_data, capsys):
    task = rlbench_data / "open_drawer"
    assert main(["inspect", str(task), "--json"]) == 0
    infos = json.loads(capsys.readouterr().out)
    assert isinstance(infos, list) and len(infos) == 6
    assert main(["inspect", str(task)]) == 0
    table = capsys.readouterr().out
    assert "episode5" in table and "open the bottom drawer" in table


@pytest.mark.parametrize("stage", [0, 1, 2])
def test_render_writes_sheet_and_npz(episode_dir, tmp_path, stage, capsys):
    out, npz = tmp_path / "views.png", tmp_path / "views.npz"
    args = [
        "render",
        str(episode_dir),
        "--frame",
        "5",
        "--stage",
        str(stage),
        "--image-size",
        "64",
        "--out",
        str(out),
        "--npz",
        str(npz),
    ]
    assert main(args) == 0
    sheet = Image.open(out)
    assert sheet.width > 5 * 64 and sheet.height > 2 * 64
    data = np.load(npz)
    assert data["images"].shape == (5, 7, 64, 64) and data["images"].dtype == np.float32
    assert data["mask"].shape == (5, 64, 64) and data["mask"].dtype == bool
    assert data["mask"].any(axis=(1, 2)).sum() >= (5 if stage == 0 else 2)
    assert list(data["channels"]) == ["r", "g", "b", "depth", "x", "y", "z"]
    assert data["T_world_cam"].shape == (5, 4, 4) and data["half_extent"].shape == (5,)
    np.testing.assert_allclose(data["half_extent"], 0.5 / 2**stage)
    m = data["mask"]
    xyz = data["images"][:, 4:7].transpose(0, 2, 3, 1)[m]
    assert (xyz >= np.array([-0.3, -0.5, 0.6]) - 1e-6).all() and (xyz <= np.array([0.7, 0.5, 1.6]) + 1e-6).all()
    if stage > 0:  # default pose: the next keyframe's gripper pose
        ep = RLBenchEpisode(episode_dir)
        nxt = next(k for k in ep.keyframes if k > 5)
        np.testing.assert_allclose(data["pose"], ep.states[nxt].gripper_pose)
        np.testing.assert_allclose(data["T_world_cam"][:, :3, 3], np.repeat(data["pose"][None, :3], 5, 0), atol=1e-6)


def test_render_explicit_pose(episode_dir, tmp_path):
    npz = tmp_path / "v.npz"
    pose = ["0.2", "0.0", "0.9", "0", "0", "0", "1"]
    assert (
        main(
            [
                "render",
                str(episode_dir),
                "--frame",
                "0",
                "--stage",
                "1",
                "--pose",
                *pose,
                "--out",
                str(tmp_path / "v.png"),
                "--npz",
                str(npz),
            ]
        )
        == 0
    )
    np.testing.assert_allclose(np.load(npz)["pose"], [0.2, 0.0, 0.9, 0, 0, 0, 1])


def test_errors_are_clear_and_exit_2(episode_dir, tmp_path, capsys):
    assert main(["inspect", str(tmp_path / "missing")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["render", str(episode_dir), "--frame", "500", "--out", str(tmp_path / "x.png")]) == 2
    assert "--frame 500: " in (err := capsys.readouterr().err) and "frames 0..124" in err
    assert (
        main(["render", str(episode_dir), "--frame", "0", "--cameras", "nose", "--out", str(tmp_path / "x.png")]) == 2
    )
    assert "unknown camera 'nose'" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_console_script_runs():
    result = subprocess.run(
        [sys.executable, "-m", "vihe.cli", "--version"], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0 and "vihe" in result.stdout


def test_inspect_keyframe_thresholds(episode_dir, capsys):
    assert main(["inspect", str(episode_dir), "--json", "--stopping-delta", "0.02"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["keyframes"] == RLBenchEpisode(episode_dir).find_keyframes(stopping_delta=0.02)


def test_render_rejects_bad_pose(episode_dir, tmp_path, capsys):
    args = ["render", str(episode_dir), "--frame", "0", "--stage", "1", "--out", str(tmp_path / "v.png")]
    assert main(args + ["--pose", "0", "0", "1", "0", "0", "0", "0"]) == 2
    assert "--pose 0.0 0.0 1.0 0.0 0.0 0.0 0.0: expected" in (err := capsys.readouterr().err)
    assert "non-zero quaternion" in err
    assert (
        main(
            [
                "render",
                str(episode_dir),
                "--frame",
                "0",
                "--pose",
                "0",
                "0",
                "1",
                "0",
                "0",
                "0",
                "1",
                "--out",
                str(tmp_path / "v.png"),
            ]
        )
        == 2
    )
    assert "only used by the in-hand stages" in capsys.readouterr().err


def test_quickstart_renders_trains_evaluates_and_predicts(rlbench_data, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("VIHE_RLBENCH_DATA", str(rlbench_data))
    monkeypatch.setenv("VIHE_CACHE_DIR", str(tmp_path / "cache"))
    from tests.conftest import TINY
    from vihe.training import config

    # The quickstart imports load_train_config when it runs, so it trains the tiny network. (This
    # patched the policy presets' loader before, which the training settings never saw.)
    real = config.load_train_config
    monkeypatch.setattr(
        config, "load_train_config", lambda name, overrides=None: real(name, TINY + list(overrides or []))
    )
    assert (
        main(
            [
                "quickstart",
                "--mode",
                "rlbench",
                "--image-size",
                "32",
                "--train-steps",
                "2",
                "--out",
                str(tmp_path / "qs"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert (tmp_path / "qs" / "stage2.png").is_file()
    (run,) = (tmp_path / "qs").glob("run-*")
    assert (run / "stages.png").is_file() and (run / "latest").is_file()
    assert "| stage2 |" in out and "done: run folder" in out


def test_render_applies_the_settings_an_episode_declares(episode_dir, tmp_path, capsys):
    """A native episode that declares a workspace and cameras renders with them unless
    ``--bounds`` / ``--cameras`` say otherwise (a simulator's demonstration needs no flags)."""
    from tests.data.test_native import _convert

    small = [0.0, -0.25, 0.75, 0.5, 0.25, 1.25]
    path, starts = _convert(
        RLBenchEpisode(episode_dir),
        tmp_path / "native" / "episode0",
        stride=1000,
        settings={"workspace": small, "data.cameras": ["front"]},
    )
    npz = tmp_path / "v.npz"
    assert (
        main(
            [
                "render",
                str(path),
                "--frame",
                str(starts[0]),
                "--image-size",
                "32",
                "--out",
                str(tmp_path / "v.png"),
                "--npz",
                str(npz),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "settings the episode declares" in printed and "workspace, data.cameras" in printed
    np.testing.assert_allclose(np.load(npz)["half_extent"], 0.25)  # the declared cube, not RLBench's
    points_declared = int(printed.split(" points)")[0].rsplit(", ", 1)[1])
    assert (
        main(
            [
                "render",
                str(path),
                "--frame",
                str(starts[0]),
                "--image-size",
                "32",
                "--out",
                str(tmp_path / "w.png"),
                "--npz",
                str(npz),
                "--cameras",
                *DEFAULT_CAMERAS,
                "--bounds",
                *map(str, small),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "settings the episode declares" not in printed
    assert 0 < points_declared < int(printed.split(" points)")[0].rsplit(", ", 1)[1])  # one camera < all of them


def test_library_errors_name_parameters_and_the_command_line_names_its_flags(capsys):
    from vihe.config import apply_overrides
    from vihe.errors import ConfigError
    from vihe.serving.server import SafetyLimits
    from vihe.training.config import load_train_config

    with pytest.raises(ConfigError) as raised:
        SafetyLimits(max_translation=0.0)
    assert str(raised.value).startswith("max_translation: expected metres > 0") and "--" not in str(raised.value)
    with pytest.raises(ConfigError) as raised:
        apply_overrides(load_train_config("cpu-small").policy, ["rig.zoom"])
    assert str(raised.value) == "overrides 'rig.zoom': expected key=value"

    assert main(["train", "--data", ".", "--out", "x", "--steps", "3", "--set", "rig.zoom"]) == 2
    assert "vihe train: error: --set 'rig.zoom': expected key=value" in capsys.readouterr().err
