"""The viewer itself: a live viser server with a frame slider and layer switches
(:class:`LiveViewer`), or one self-contained HTML file that plays the frames as a timeline
(:func:`write_html`).

Why viser: its web client ships inside the Python wheel (no download at run time, no network to
open a page or a saved file), it follows the OpenCV camera convention vihe uses, and it can write
a scene as a single HTML file with the client and the data inlined (``as_html``). rerun-sdk also
records offline, but its viewer is a separate native/wasm application, not one file to attach.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from vihe.errors import VIHEError
from vihe.io import atomic_open
from vihe.ports import check_port_free, free_port
from vihe.viewer.draw import VIEW_DIRECTION, draw_episode, draw_frame
from vihe.viewer.scene import SceneBuilder

log = logging.getLogger(__name__)


def _start_server(host: str, port: int):
    import viser

    check_port_free(host, port)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    if server.get_port() != port:  # taken between our check and viser's bind
        server.stop()
        raise VIHEError(f"port {port} on {host} is in use; pick another")
    return server


def _set_up(server, builder: SceneBuilder) -> None:
    """World z up, the camera looking at the workspace from the front and above, the episode."""
    view = builder.view
    lo, hi = np.asarray(view.bounds[:3]), np.asarray(view.bounds[3:])
    center, size = (lo + hi) / 2, float(np.max(hi - lo))
    server.scene.set_up_direction("+z")
    # Aimed a little above the centre, so the views' gallery above the workspace is in the picture.
    target = center + np.array([0.0, 0.0, 0.3 * size])
    server.initial_camera.look_at = tuple(target)
    server.initial_camera.position = tuple(target + 1.1 * VIEW_DIRECTION * size)
    draw_episode(server.scene, view)


class LiveViewer:
    """``vihe view`` without ``--html``: a viser server on ``host:port`` until closed."""

    def __init__(self, builder: SceneBuilder, host: str = "127.0.0.1", port: int = 8080, frame: int | None = None):
        self.builder, self.host = builder, host
        self.server = _start_server(host, port)
        self.port = port
        _set_up(self.server, builder)
        frames = builder.view.frames
        start = frames.index(frame) if frame in frames else 0
        gui = self.server.gui
        self.info = gui.add_markdown("")
        self.slider = gui.add_slider("frame", min=0, max=max(len(frames) - 1, 1), step=1, initial_value=start)
        self.slider.disabled = len(frames) == 1
        self.views = gui.add_checkbox("rendered views (gallery)", initial_value=True)
        self.cloud = gui.add_checkbox("point cloud", initial_value=True)
        for control in (self.slider, self.views, self.cloud):
            control.on_update(lambda _: self.show(frames[int(self.slider.value)]))
        self.show(frames[start])

    @property
    def url(self) -> str:
        host = "localhost" if self.host in ("127.0.0.1", "0.0.0.0", "::") else self.host
        return f"http://{host}:{self.port}"

    def show(self, frame: int) -> None:
        content = self.builder.frame(frame)  # computed before the old frame goes, so the page never flashes empty
        self.server.scene.remove_by_name("/frame")
        lines = draw_frame(
            self.server.scene, self.builder.view, content, bool(self.views.value), bool(self.cloud.value)
        )
        self.info.content = "\n\n".join(lines)

    def serve_forever(self) -> None:
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            self.close()

    def close(self) -> None:
        self.server.stop()


def write_html(builder: SceneBuilder, out: str | Path, seconds_per_frame: float = 2.0) -> Path:
    """Write one self-contained HTML file (viser's client and the scene inlined; opens from disk
    with no network): every offered frame in turn on the page's timeline, ``seconds_per_frame``
    each. Written atomically."""
    frames = builder.view.frames
    contents = [builder.frame(f) for f in frames]  # errors (a bad frame, a policy) before any file
    server = _start_server("127.0.0.1", free_port())
    try:
        _set_up(server, builder)
        serializer = server.get_scene_serializer()
        for content in contents:
            server.scene.remove_by_name("/frame")
            draw_frame(server.scene, builder.view, content)
            serializer.insert_sleep(seconds_per_frame if len(frames) > 1 else 0.0)
        html = serializer.as_html()
    finally:
        server.stop()
    out = Path(out)
    with atomic_open(out, "w") as handle:
        handle.write(html)
    log.info("wrote %s (%d frame(s), %.1f MB)", out, len(frames), out.stat().st_size / 1e6)
    return out
