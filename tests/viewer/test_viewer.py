"""``vihe view``: the scene's content against independent computations, and the page as a person
sees it in headless Chromium (the live server and the ``--html`` file opened from disk)."""

from __future__ import annotations

import importlib.util
import os
import socket

import numpy as np
import pytest
from PIL import Image

from tests.conftest import TINY
from vihe.cli import main
from vihe.viewer.browser import find_chromium


def _browser_or_skip() -> None:
    missing = []
    if find_chromium() is None:
        missing.append("Chromium (Debian: apt-get install chromium)")
    if importlib.util.find_spec("playwright") is None:
        missing.append("playwright (pip install 'vihe[dev]')")
    if missing:
        message = f"the browser test needs {' and '.join(missing)}"
        if os.environ.get("CI"):  # CI installs both: their absence is a failure there
            pytest.fail(message)
        pytest.skip(message)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny VIHE policy with RLBench's cameras and workspace, saved as a checkpoint folder."""
    from vihe.policies.vihe.policy import VIHEPolicy
    from vihe.training.config import load_train_config

    config = load_train_config("cpu-small", TINY).policy
    folder = tmp_path_factory.mktemp("viewer") / "checkpoint"
    VIHEPolicy(config).save_pretrained(folder)
    return folder


def _assert_drawn(png, rows_dropped: int = 0) -> None:
    """Enough non-background pixels, and the gripper frames' red, green and blue axes."""
    image = np.asarray(Image.open(png).convert("RGB")).astype(int)
    body = image[: image.shape[0] - rows_dropped]
    drawn = (np.abs(body - 255).sum(-1) > 40).mean()
    assert drawn > 0.05, f"only {drawn:.1%} of the page differs from the white background"
    r, g, b = body[..., 0], body[..., 1], body[..., 2]
    counts = {
        "red": int(((r > g + 80) & (r > b + 80)).sum()),  # a colour dominates the other two
        "green": int(((g > r + 50) & (g > b + 50)).sum()),
        "blue": int(((b > r + 60) & (b > g + 40)).sum()),
    }
    assert min(counts.values()) >= 10, f"axis colours missing from the screenshot: {counts}"


def test_the_scene_holds_the_episode_and_every_stage(episode_dir, checkpoint):
    from scipy.spatial.transform import Rotation

    from vihe.data.episodes import episode_keyframes, open_episode
    from vihe.data.pointcloud import points_inside_bounds
    from vihe.policies.factory import make_policy
    from vihe.viewer.scene import SceneBuilder

    episode = open_episode(episode_dir)
    policy = make_policy(checkpoint)
    cfg = policy.config
    builder = SceneBuilder(episode, policy, "tiny")
    keyframes = episode_keyframes(episode, cfg.data.stopping_delta, cfg.data.stopped_buffer)
    view = builder.view
    assert view.frames == sorted({0, *keyframes}) and view.cameras == tuple(cfg.data.cameras)
    np.testing.assert_allclose(view.trajectory, [s.gripper_pose[:3] for s in episode.states], atol=1e-6)
    np.testing.assert_allclose(view.keyframe_poses, [episode.states[k].gripper_pose for k in keyframes])

    frame = builder.frame(keyframes[0])  # a decision after the first keyframe, towards the second
    assert frame.target_keyframe == keyframes[1] and frame.step == 1
    assert len(frame.points) > 1000 and points_inside_bounds(frame.points, cfg.workspace).all()

    observation = episode.observation(keyframes[0], tuple(cfg.data.cameras))
    prediction = policy.predict(observation, episode.instructions[0], step=1)
    target = episode.states[keyframes[1]].gripper_pose
    assert [s.stage for s in frame.stages] == list(range(cfg.num_stages))
    for stage, expected in zip(frame.stages, prediction.stage_poses):
        np.testing.assert_allclose(stage.pose, expected, atol=1e-6)
        # the decoded position is the best candidate, and it is drawn first
        np.testing.assert_allclose(stage.candidates[0], stage.pose[:3], atol=1e-5)
        assert stage.scores[0] == 1.0 and (np.diff(stage.scores) <= 0).all()
        assert abs(stage.error_cm - np.linalg.norm(stage.pose[:3] - target[:3]) * 100) < 1e-6
        angle = (Rotation.from_quat(stage.pose[3:]).inv() * Rotation.from_quat(target[3:])).magnitude()
        assert abs(stage.error_deg - np.rad2deg(angle)) < 1e-3
        assert stage.views.shape == (5, cfg.rig.image_size, cfg.rig.image_size, 3)
    # the in-hand rig of stage 1 sits at stage 0's prediction
    np.testing.assert_allclose(frame.stages[1].T_world_rig[:3, 3], frame.stages[0].pose[:3], atol=1e-5)
    last = builder.frame(keyframes[-1])
    assert last.target_pose is None and all(s.error_cm is None for s in last.stages)

    # without a policy the episode decides: RLBench declares nothing, so RLBench's cameras and bounds
    from vihe.data.pointcloud import DEFAULT_BOUNDS, DEFAULT_CAMERAS

    bare = SceneBuilder(episode)
    assert bare.view.cameras == DEFAULT_CAMERAS and bare.view.bounds == DEFAULT_BOUNDS
    assert bare.frame(0).stages == [] and bare.view.keyframes == episode.keyframes


def test_the_live_viewer_page_shows_the_cloud_markers_and_stages(episode_dir, checkpoint, tmp_path):
    _browser_or_skip()
    from vihe.data.episodes import open_episode
    from vihe.policies.factory import make_policy
    from vihe.ports import free_port
    from vihe.viewer.app import LiveViewer
    from vihe.viewer.browser import capture
    from vihe.viewer.scene import SceneBuilder

    builder = SceneBuilder(open_episode(episode_dir), make_policy(checkpoint), "tiny")
    viewer = LiveViewer(builder, "127.0.0.1", free_port())
    try:
        nodes = ("/frame/cloud", "/frame/target", "/frame/stage2/pose", "/frame/stage2/views/top", "/keyframes")
        report = capture(viewer.url, tmp_path / "live.png", wait_for=nodes)
        viewer.show(builder.view.frames[-1])  # the slider's job: the last keyframe has no target
        after = capture(viewer.url, tmp_path / "last.png", wait_for=("/frame/stage2/pose",))
    finally:
        viewer.close()
    assert report.errors == [], report.console
    assert report.drawn["points"] >= len(builder.frame(0).points), report.drawn
    _assert_drawn(tmp_path / "live.png")
    assert "/frame/target" not in after.nodes and "/frame/cloud" in after.nodes and after.errors == []


def test_the_html_file_opens_from_disk_with_no_network(episode_dir, checkpoint, tmp_path, capsys):
    _browser_or_skip()
    from vihe.viewer.browser import capture

    out = tmp_path / "episode.html"
    assert main(["view", str(episode_dir), "--checkpoint", str(checkpoint), "--frame", "0", "--html", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out and out.stat().st_size > 100_000
    report = capture(
        out.as_uri(),
        tmp_path / "html.png",
        wait_for=("/frame/cloud", "/frame/target", "/frame/stage2/pose"),
        offline=True,
    )
    assert report.errors == [] and report.blocked == [], (report.errors, report.blocked)
    assert report.drawn["points"] > 1000
    _assert_drawn(tmp_path / "html.png")

    # without a checkpoint: the episode alone, every keyframe on the timeline
    bare = tmp_path / "bare.html"
    assert main(["view", str(episode_dir), "--html", str(bare)]) == 0
    report = capture(bare.as_uri(), tmp_path / "bare.png", wait_for=("/frame/cloud", "/keyframes"), offline=True)
    assert report.errors == [] and report.blocked == [] and report.drawn["points"] > 1000
    assert not any(n.startswith("/frame/stage") for n in report.nodes)
    _assert_drawn(tmp_path / "bare.png")


@pytest.mark.needs_sim
def test_a_simulator_recording_with_the_shipped_policy(tmp_path, capsys):
    _browser_or_skip()
    from vihe.sim.generate import generate
    from vihe.viewer.browser import capture

    generate(["PickCube-v1"], 1, tmp_path / "demos", seed=0, progress=False)
    (episode,) = sorted((tmp_path / "demos" / "PickCube-v1" / "episodes").iterdir())
    out = tmp_path / "sim.html"
    assert main(["view", str(episode), "--checkpoint", "pretrained", "--html", str(out)]) == 0
    report = capture(out.as_uri(), tmp_path / "sim.png", wait_for=("/frame/cloud", "/frame/stage2/pose"), offline=True)
    assert report.errors == [] and report.blocked == [], (report.errors, report.blocked)
    _assert_drawn(tmp_path / "sim.png")


def test_bad_input_is_a_clear_error(episode_dir, checkpoint, tmp_path, capsys):
    import json

    assert main(["view", str(tmp_path / "nowhere")]) == 2
    assert "episode folder not found" in capsys.readouterr().err

    # a checkpoint that fuses a camera the episode does not have
    other = tmp_path / "other"
    other.mkdir()
    (other / "model.safetensors").write_bytes((checkpoint / "model.safetensors").read_bytes())
    config = json.loads((checkpoint / "config.json").read_text())
    config["data"]["cameras"] = ["front", "gripper_left"]
    (other / "config.json").write_text(json.dumps(config))
    assert main(["view", str(episode_dir), "--checkpoint", str(other), "--html", str(tmp_path / "x.html")]) == 2
    err = capsys.readouterr().err
    assert "gripper_left" in err and "front" in err and "Traceback" not in err
    assert not (tmp_path / "x.html").exists()

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["view", str(episode_dir), "--port", str(port)]) == 2
    err = capsys.readouterr().err
    assert f"port {port}" in err and "in use" in err

    assert main(["view", str(episode_dir), "--frame", "9999", "--html", str(tmp_path / "y.html")]) == 2
    assert "frame 9999" in capsys.readouterr().err
    assert main(["view", str(episode_dir), "--checkpoint", "ws://127.0.0.1:1", "--html", str(tmp_path / "z.html")]) == 2
    assert "VIHE policy" in capsys.readouterr().err


# Each string a hostile episode could carry, marked so that an element made from it can be told
# from the page's own: scripts (inline, in an <object>'s document, a javascript: link), a
# refresh that navigates away, requests to another host (an image, markdown's image), a style,
# markdown links and autolinks, entities, code, a table's pipes, a heading after a newline.
MARK = "vihe-xss"
HOSTILE_INSTRUCTION = " ".join(
    (
        f'<script>alert("{MARK} script")</script>',
        f'<object name="{MARK}" data="data:text/html,<script>parent.alert(1)</script>"></object>',
        f'<meta name="{MARK}" http-equiv="refresh" content="0;url=http://127.0.0.2:9/{MARK}">',
        f'<img src="http://127.0.0.2:9/{MARK}.png">',
        f"<style>/*{MARK}*/ p {{ color: red !important }}</style>",
        f'<a href="javascript:alert(1)">{MARK} anchor</a>',
        f"[{MARK} link](javascript:alert(1)) ![{MARK}](http://127.0.0.2:9/md.png) <https://127.0.0.2/{MARK}>",
        f"www.{MARK}.example https://{MARK}.example/x {MARK}@example.com",
        f"&lt;b&gt;{MARK}&lt;/b&gt; &amp; &#60;i&#62; `{MARK}` ``x`` a | b | c **bold** _it_ ~~gone~~",
        "\n# heading\n| a | b |\n|---|---|\n",
        "long" * 500,
    )
)
# A folder name holds no "/": browsers read a backslash in an http URL as one, and a <style>
# needs no end tag.
HOSTILE_FOLDER = f'[{MARK}](x:y) <img src="http:\\\\127.0.0.2:9\\{MARK}.png"> <style>* {{color: red}} .{MARK} {{}}'
_DANGEROUS = (
    "script style object embed iframe frame img picture source video audio meta link base a form input button svg"
)
# Every element the page gets (a MutationObserver from before viser's client runs) of a kind that
# can run, load, navigate or restyle, when it came from a hostile string: reported to the test as
# it appears, so a page that navigates away still tells.
_WATCH_JS = f"""
const dangerous = new Set({_DANGEROUS.split()!r});
new MutationObserver((records) => {{
  for (const record of records) for (const node of record.addedNodes) {{
    if (node.nodeType !== 1) continue;
    for (const el of [node, ...node.querySelectorAll("*")])
      if (dangerous.has(el.localName) && el.outerHTML.toLowerCase().includes("{MARK}"))
        window.__viheHostile(el.outerHTML.slice(0, 200));
  }}
}}).observe(document, {{ childList: true, subtree: true }});
"""


def _hostile_episode(source_dir, root):
    """A native episode from the RLBench one's first frames, its images at frame 0 (front camera),
    named ``HOSTILE_FOLDER`` and instructed ``HOSTILE_INSTRUCTION``."""
    from vihe.data.recording import EpisodeWriter
    from vihe.data.rlbench import RLBenchEpisode

    source = RLBenchEpisode(source_dir)
    views = source.observation(0, cameras=("front",)).cameras
    path = root / HOSTILE_FOLDER
    with EpisodeWriter(path, task="open_drawer", instructions=[HOSTILE_INSTRUCTION]) as writer:
        for t, state in enumerate(source.states[:12]):
            writer.add_frame(state.gripper_pose, state.gripper_open, views if t == 0 else None, keyframe=t in (5, 11))
    return path


def test_hostile_episode_text_shows_literally_in_the_live_viewer(episode_dir, tmp_path):
    """One page load of the live viewer on an episode whose instruction and folder name are HTML
    and markdown injections: nothing runs, loads, navigates or restyles; the text reads as given."""
    _browser_or_skip()
    from playwright.sync_api import Error as PlaywrightError
    from playwright.sync_api import sync_playwright

    from vihe.data.episodes import open_episode
    from vihe.ports import free_port
    from vihe.viewer.app import LiveViewer
    from vihe.viewer.browser import CHROMIUM_ARGS
    from vihe.viewer.scene import SceneBuilder

    episode = open_episode(_hostile_episode(episode_dir, tmp_path))
    assert episode.path.name == HOSTILE_FOLDER
    viewer = LiveViewer(SceneBuilder(episode), "127.0.0.1", free_port())
    own = f"127.0.0.1:{viewer.port}"
    dialogs, navigations, outside, hostile = [], [], [], []
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=find_chromium(), args=list(CHROMIUM_ARGS))
            try:
                page = browser.new_page()
                page.expose_function("__viheHostile", hostile.append)
                page.add_init_script(_WATCH_JS)
                page.on("dialog", lambda dialog: (dialogs.append(dialog.message), dialog.dismiss()))

                def only_own_host(route) -> None:
                    url = route.request.url
                    if route.request.is_navigation_request() and route.request.frame == page.main_frame:
                        navigations.append(url)  # a new document in the tab: the page going away
                    if url.startswith(("data:", "blob:")) or url.split("/")[2] == own:
                        route.continue_()
                    else:
                        outside.append(url)
                        route.abort()

                page.route("**/*", only_own_host)
                page.goto(f"http://{own}", wait_until="load", timeout=60_000)
                try:
                    summary = page.wait_for_function(
                        "() => [...document.querySelectorAll('p')].map((p) => p.textContent)"
                        ".find((text) => text.startsWith('frame 0 of'))",
                        timeout=60_000,
                    ).json_value()
                except PlaywrightError as exc:  # the page went away: the assertions below say why
                    summary = f"(no summary: {exc.message})"
                page.wait_for_timeout(1500)  # time for a refresh, a frame's script or an image to act
                url = page.url
            finally:
                browser.close()
    finally:
        viewer.close()
    assert dialogs == [] and outside == [] and hostile == [], (dialogs, outside, hostile)
    assert navigations == [f"http://{own}/"] and url == f"http://{own}/", (navigations, url)
    expected = f"frame 0 of {HOSTILE_FOLDER}, decision 0: {HOSTILE_INSTRUCTION!r}"
    assert summary.replace("\u2060", "") == expected  # less the invisible autolink breaker
