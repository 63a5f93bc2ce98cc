import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image

import vihe
from vihe.cli import main
from vihe.data.episodes import find_episodes
from vihe.data.pointcloud import DEFAULT_BOUNDS, DEFAULT_CAMERAS, fuse_point_cloud
from vihe.data.rlbench import RLBenchEpisode
from vihe.rendering.contact_sheet import render_sheet
from vihe.rendering.rasterizer import rasterize
from vihe.rendering.rigs import RigConfig, Workspace, stage_rig


def _as_json(value):
    """``value`` as the command prints it (tuples become lists, numpy scalars numbers)."""
    return json.loads(json.dumps(value))


def test_inspect_episode_json(episode_dir, capsys):
    assert main(["inspect", str(episode_dir), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    episode = RLBenchEpisode(episode_dir)
    assert info == _as_json(episode.describe())  # every camera's calibration included
    assert info["frames"] == 125 and info["keyframes"] == episode.keyframes
    assert info["instructions"][0] == "open the top drawer" and info["variation"] == 2
    np.testing.assert_array_equal(info["cameras"]["front"]["extrinsics"], episode.camera("front", 0).extrinsics)


def test_inspect_task_table_and_json(rlbench_data, capsys):
    task = rlbench_data / "open_drawer"
    episodes = find_episodes(task)
    assert main(["inspect", str(task), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == [_as_json(e.describe()) for e in episodes]
    assert main(["inspect", str(task)]) == 0
    header, rule, *rows = capsys.readouterr().out.splitlines()
    assert header.split() == ["episode", "var", "frames", "keyframes", "cameras", "instruction"] and set(rule) == {"-"}
    assert [row.split(None, 5) for row in rows] == [
        [
            e.path.name,
            str(e.variation),
            str(e.num_frames),
            ",".join(map(str, e.keyframes)),
            ",".join(e.cameras),
            e.instructions[0],
        ]
        for e in episodes
    ]
    assert rows[5].endswith("open the bottom drawer")


def _library_views(episode_dir, frame: int, stage: int, image_size: int, pose=None):
    """``(images (5, 7, H, W), mask (5, H, W), view names, points)`` of ``frame`` as the library
    renders it without the command: RLBench's cameras fused in RLBench's workspace, through the
    rig of RigConfig's defaults (the command's) at ``pose`` for the in-hand stages."""
    workspace = Workspace(tuple(DEFAULT_BOUNDS))
    observation = RLBenchEpisode(episode_dir).observation(frame, DEFAULT_CAMERAS)
    points, colors = fuse_point_cloud(observation, DEFAULT_CAMERAS, workspace.bounds)
    rig = RigConfig(image_size=image_size)
    pose_t = None if pose is None else torch.tensor(np.asarray(pose)[None], dtype=torch.float32)
    cameras = stage_rig(workspace, rig, stage, pose_t, 1, torch.device("cpu"))
    render = rasterize(
        torch.from_numpy(points)[None], torch.from_numpy(colors)[None], cameras, splat_radius=rig.splat_radius
    )
    return render.images[0].numpy(), render.mask[0].numpy(), list(cameras.names), len(points)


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
    data = np.load(npz)
    ep = RLBenchEpisode(episode_dir)
    pose = None if stage == 0 else ep.states[next(k for k in ep.keyframes if k > 5)].gripper_pose
    images, mask, names, points = _library_views(episode_dir, 5, stage, 64, pose)
    np.testing.assert_array_equal(data["mask"], mask)
    np.testing.assert_allclose(data["images"], images, atol=1e-6)
    assert data["images"].dtype == np.float32 and data["mask"].any(axis=(1, 2)).sum() >= (5 if stage == 0 else 2)
    assert f"(5 views, 64x64, {points} points)" in capsys.readouterr().out
    # The sheet's tiles (below the titles, right of the row names) are the library's sheet of them.
    sheet, expected = np.asarray(Image.open(out).convert("RGB")), np.asarray(render_sheet(images, mask, names, "-"))
    assert sheet.shape == expected.shape
    np.testing.assert_array_equal(sheet[56:, 90:], expected[56:, 90:])
    assert list(data["channels"]) == ["r", "g", "b", "depth", "x", "y", "z"]
    np.testing.assert_allclose(data["half_extent"], 0.5 / 2**stage)
    m = data["mask"]
    xyz = data["images"][:, 4:7].transpose(0, 2, 3, 1)[m]
    assert (xyz >= np.array([-0.3, -0.5, 0.6]) - 1e-6).all() and (xyz <= np.array([0.7, 0.5, 1.6]) + 1e-6).all()
    if stage > 0:  # default pose: the next keyframe's gripper pose
        np.testing.assert_allclose(data["pose"], pose)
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


def test_console_script_runs(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "vihe.cli", *args], capture_output=True, text=True, check=False)

    result = run("--version")
    assert result.returncode == 0 and result.stdout == f"vihe {vihe.__version__}\n"
    result = run("inspect", str(tmp_path / "missing"))  # python -m vihe.cli exits with main's status
    assert (
        result.returncode == 2 and result.stderr.startswith("vihe inspect: error: ") and "no such file" in result.stderr
    )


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


def test_quickstart_renders_trains_evaluates_and_predicts(rlbench_data, episode_dir, tmp_path, capsys, monkeypatch):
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
    # The sheets: frame 0 of the first episode, at --image-size, in-hand at its first keyframe.
    episode = RLBenchEpisode(episode_dir)
    for stage in (0, 1, 2):
        data = np.load(tmp_path / "qs" / f"stage{stage}.npz")
        pose = None if stage == 0 else episode.states[episode.keyframes[0]].gripper_pose
        images, mask, _, _ = _library_views(episode_dir, 0, stage, 32, pose)
        np.testing.assert_array_equal(data["mask"], mask)
        np.testing.assert_allclose(data["images"], images, atol=1e-6)
    # The run: --train-steps steps, then the offline report of its checkpoint on the held-out
    # episode (the task's last): the errors the training loop's validation found for them.
    from vihe.evaluation.offline import format_report

    (run,) = (tmp_path / "qs").glob("run-*")
    assert (run / "latest").read_text().strip() == "step_0000002" and (run / "stages.png").is_file()
    summary, held_out = json.loads((run / "train_summary.json").read_text()), find_episodes(episode_dir.parent)[-1]
    assert summary["steps"] == 2 and summary["validation"]["samples"] == len(held_out.keyframes)
    assert f"validating on {held_out.path.name} ..." in out
    assert format_report(summary["validation"]) in out
    assert f"done: run folder {run} " in out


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


def test_bad_outputs_ports_and_numbers_are_refused_before_any_work(episode_dir, tmp_path, capsys):
    """Each is a clean error, exit 2, checked before the episode, the model or the data is read."""
    folder = tmp_path / "a_folder"
    folder.mkdir()
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    ep = str(episode_dir)
    render = ["render", ep, "--frame", "0"]
    for argv, message in (
        ([*render, "--out", str(folder)], f"--out {folder}: is a folder"),
        ([*render, "--out", str(a_file / "sheet.png")], f"{a_file} is not a folder"),
        ([*render, "--out", str(tmp_path / "s.png"), "--npz", str(folder)], f"--npz {folder}: is a folder"),
        ([*render, "--out", str(tmp_path / "s.png"), "--bounds", "0", "0", "0", "0", "1", "1"], "expected x0 < x1"),
        (["view", ep, "--html", str(folder)], f"--html {folder}: is a folder"),
        (["predict", "--checkpoint", "pretrained", ep, "--frame", "0", "--out", str(folder)], "is a folder"),
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (argv, err)
    assert not (tmp_path / "s.png").exists()
    # Values the argument's type refuses: argparse's usage error, exit 2, before anything loads.
    for argv, message in (
        ([*render, "--out", "s.png", "--bounds", "nan", "0", "0", "1", "1", "1"], "expected a finite number, got nan"),
        ([*render, "--out", "s.png", "--bounds", "0", "0", "0", "inf", "1", "1"], "expected a finite number, got inf"),
        (["serve", "--policy", "pretrained", "--port", "99999"], "expected a port from 0 to 65535, got 99999"),
        (["view", ep, "--port", "99999"], "expected a port from 0 to 65535, got 99999"),
        (["view", ep, "--html", "v.html", "--seconds-per-frame", "-1"], "expected a positive number, got -1"),
        (["evaluate-offline", "--checkpoint", "pretrained", "--data", ep, "--batch-size", "0"], "positive integer"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2, argv
        assert message in capsys.readouterr().err, argv
