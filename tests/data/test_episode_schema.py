"""The native episode.json schema: camera names stay inside the episode, malformed files are refused
naming the key path, on read (every command) and on write."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vihe.cli import main
from vihe.data.episodes import open_episode
from vihe.data.native import EPISODE_FILE, NativeEpisode
from vihe.data.observation import CameraObservation
from vihe.data.recording import EpisodeWriter
from vihe.errors import EpisodeFormatError
from vihe.geometry.cameras import PinholeCamera
from vihe.testing.episodes import write_tiny_episode


@pytest.fixture()
def tiny(tmp_path):
    return write_tiny_episode(tmp_path / "data" / "episode0")


def _edit(folder, change) -> None:
    meta = json.loads((folder / EPISODE_FILE).read_text())
    change(meta)
    (folder / EPISODE_FILE).write_text(json.dumps(meta))


def _rename_camera(meta, old, new):
    meta["cameras"] = [new if c == old else c for c in meta["cameras"]]
    for by_camera in meta["camera_params"].values():
        by_camera[new] = by_camera.pop(old)


@pytest.mark.parametrize("name", ["../../x/front", "/abs/path", "..", ".front", "a/b", "front\n", ""])
def test_a_camera_name_that_is_a_path_is_refused_on_read(tiny, tmp_path, name, capsys):
    outside = tmp_path / "x"
    outside.mkdir()
    (outside / "front_rgb").mkdir()  # what ../../x/front would read
    _edit(tiny, lambda m: _rename_camera(m, "front", name))
    with pytest.raises(EpisodeFormatError, match=r"camera name") as info:
        NativeEpisode(tiny).observation(0)
    assert repr(name)[:20] in str(info.value)
    assert main(["inspect", str(tiny)]) == 2
    assert "camera name" in capsys.readouterr().err


def _view() -> CameraObservation:
    return CameraObservation(
        rgb=np.zeros((4, 4, 3), np.uint8),
        depth=np.ones((4, 4), np.float32),
        camera=PinholeCamera(np.eye(3), np.eye(4), 0.01, 3.0, 4, 4),
    )


@pytest.mark.parametrize("name", ["../../x/front", "/abs/path", "..", ".hidden", "a/b"])
def test_a_camera_name_that_is_a_path_is_refused_on_write_and_nothing_is_written(tmp_path, name):
    view = _view()
    root = tmp_path / "root"
    with (
        pytest.raises(EpisodeFormatError, match="camera name") as info,
        EpisodeWriter(root / "a" / "b" / "episode0", task="t", instructions=["x"]) as writer,
    ):
        writer.add_frame([0, 0, 0, 0, 0, 0, 1], 1.0, {name: view}, keyframe=True)
    assert repr(name) in str(info.value)
    assert [p.name for p in tmp_path.rglob("*") if p.is_file()] == []  # nothing inside or outside the folder
    assert not (tmp_path / "x").exists() and not (root / "abs").exists()


def _set(path, value):
    def change(meta):
        parent = meta
        for part in path[:-1]:
            parent = parent[part]
        parent[path[-1]] = value

    return change


def _drop_camera_params(meta):
    del meta["camera_params"]["0"]["wrist"]


NAN = float("nan")
CASES = {
    "cameras a string": (_set(["cameras"], "front"), r"cameras: expected array, got a string"),
    "no instruction": (_set(["instructions"], []), r"instructions: expected at least 1 item"),
    "instructions a number": (_set(["instructions"], 5), r"instructions: expected array, got an integer"),
    "one instruction string": (
        _set(["instructions"], "open the drawer"),
        r"instructions: expected array, got a string",
    ),
    "rendered a number": (_set(["rendered"], 5), r"rendered: expected array, got an integer"),
    "intrinsics a string": (
        _set(["camera_params", "0", "front", "intrinsics"], "K"),
        r"camera_params\.0\.front\.intrinsics: expected array, got a string",
    ),
    "near a string": (
        _set(["camera_params", "2", "wrist", "near"], "abc"),
        r"camera_params\.2\.wrist\.near: expected number",
    ),
    "a camera without parameters": (_drop_camera_params, r"camera_params\.0: missing camera 'wrist'"),
    "settings a list": (_set(["settings"], [1, 2]), r"settings: expected object, got an array"),
    "keyframe a string": (_set(["keyframes"], ["a"]), r"keyframes\[0\]: expected integer, got a string"),
    "keyframe out of range": (_set(["keyframes"], [1, 3]), r"keyframes\[1\]: frame 3 out of range \(the episode has 3"),
    "keyframe negative": (_set(["keyframes"], [-1]), r"keyframes\[0\]: expected >= 0"),
    "rendered out of range": (_set(["rendered"], [0, 7]), r"rendered\[1\]: frame 7 out of range"),
    "NaN pose": (
        _set(["frames", "gripper_pose", 1, 0], NAN),
        r"frames\.gripper_pose\[1\]\[0\]: expected a finite number",
    ),
    "inf extrinsics": (
        _set(["camera_params", "0", "front", "extrinsics", 0, 3], float("inf")),
        r"camera_params\.0\.front\.extrinsics\[0\]\[3\]: expected a finite number",
    ),
    "NaN intrinsics": (
        _set(["camera_params", "2", "front", "intrinsics", 0, 0], NAN),
        r"camera_params\.2\.front\.intrinsics\[0\]\[0\]: expected a finite number",
    ),
    "short pose": (_set(["frames", "gripper_pose", 0], [0, 0, 1]), r"frames\.gripper_pose\[0\]: expected 7 item"),
    "a frame list too short": (
        _set(["frames", "gripper_open"], [1.0]),
        r"frames\.gripper_open: expected 3 entries \(one per frame",
    ),
    "intrinsics 2x2": (
        _set(["camera_params", "0", "front", "intrinsics"], [[1, 0], [0, 1]]),
        r"camera_params\.0\.front\.intrinsics: expected 3 item",
    ),
    "zero quaternion": (
        _set(["frames", "gripper_pose", 0], [0] * 7),
        r"frames\.gripper_pose\[0\]: expected a unit quaternion",
    ),
    "missing frames": (lambda m: m.pop("frames"), r"<root>: missing key 'frames'"),
    "height a float": (_set(["camera_params", "0", "front", "height"], 4.5), r"height: expected integer"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_malformed_episode_json_is_refused_naming_the_key(tiny, case, capsys):
    change, message = CASES[case]
    _edit(tiny, change)
    with pytest.raises(EpisodeFormatError, match=message):
        _ = open_episode(tiny).meta
    assert main(["inspect", str(tiny), "--json"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vihe inspect: error: ") and "Traceback" not in err and len(err) < 400


@pytest.mark.parametrize(
    "text, message",
    [
        ("[" * 100_000, "nested too deeply"),
        ('{"format": "vihe-episode", "version": 1, "settings": ' + "[" * 100_000, "nested too deeply"),
        (b"\xff\xfe\x00\xd8garbage", "not valid JSON"),
        ("", "not valid JSON"),
    ],
)
def test_undecodable_files_are_refused(tiny, text, message):
    data = text if isinstance(text, bytes) else text.encode()
    (tiny / EPISODE_FILE).write_bytes(data)
    with pytest.raises(EpisodeFormatError, match=message):
        _ = NativeEpisode(tiny).meta


def test_the_json_nan_literal_is_refused(tiny):
    text = (tiny / EPISODE_FILE).read_text().replace('"gripper_open": [1.0,', '"gripper_open": [NaN,', 1)
    assert "NaN" in text
    (tiny / EPISODE_FILE).write_text(text)
    with pytest.raises(EpisodeFormatError, match=r"frames\.gripper_open\[0\]: expected a finite number"):
        _ = NativeEpisode(tiny).meta


def test_the_tiny_episode_is_valid_and_every_command_reader_validates(tiny, tmp_path, capsys):
    assert main(["inspect", str(tiny), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["instructions"] == ["open the drawer", "pull it"]
    _edit(tiny, _set(["instructions"], "open the drawer"))
    # render, view and train read the file through the same reader: each refuses it, exit 2.
    for argv in (
        ["render", str(tiny), "--frame", "0", "--out", str(tmp_path / "s.png")],
        ["view", str(tiny), "--html", str(tmp_path / "v.html")],
        ["train", "--data", str(tiny), "--steps", "1", "--out", str(tmp_path / "run")],
    ):
        assert main(argv) == 2, argv
        assert "instructions: expected array, got a string" in capsys.readouterr().err, argv
    assert not (tmp_path / "s.png").exists() and not (tmp_path / "v.html").exists()


def test_the_writer_refuses_what_readers_would_refuse(tmp_path):
    with (
        pytest.raises(EpisodeFormatError, match="frame 0: gripper_pose must be 7 finite numbers"),
        EpisodeWriter(tmp_path / "e", task="t", instructions=["x"]) as writer,
    ):
        writer.add_frame([np.nan, 0, 0, 0, 0, 0, 1], 1.0)
    with (
        pytest.raises(EpisodeFormatError, match=r"frames\.gripper_open\[0\]: expected a finite number"),
        EpisodeWriter(tmp_path / "e", task="t", instructions=["x"]) as writer,
    ):
        writer.add_frame([0, 0, 0, 0, 0, 0, 1], float("nan"), {"front": _view()}, keyframe=True)
    assert not (tmp_path / "e").exists()
