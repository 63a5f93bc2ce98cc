"""Open a viewer page in headless Chromium and take a screenshot, collecting what the page logs:
how the tests see the viewer as a person would, and how ``docs/viewer.png`` is made.

Uses Playwright (``pip install vihe[dev]``) driving the system's Chromium (Debian's ``chromium``;
no browser download). WebGL runs on SwiftShader, Chromium's software renderer, so it works on a
machine with no GPU and no display.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from vihe.errors import VIHEError

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
# Software WebGL in a headless browser. viser's own notice about it is a warning, not an error.
CHROMIUM_ARGS = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox", "--disable-dev-shm-usage")


def find_chromium() -> str | None:
    """The Chromium executable: ``$VIHE_CHROMIUM``, else the first of the usual names on PATH."""
    explicit = os.environ.get("VIHE_CHROMIUM")
    if explicit:
        return explicit
    return next((path for name in CHROMIUM_NAMES if (path := shutil.which(name))), None)


@dataclass
class PageReport:
    """What the page showed and said: the screenshot, console errors and uncaught exceptions,
    every console line (for a failing test's message), the scene nodes the viser client holds and
    what WebGL drew in the last frame (three.js ``renderer.info.render``: calls, points, lines,
    triangles)."""

    screenshot: Path
    errors: list[str] = field(default_factory=list)
    console: list[str] = field(default_factory=list)
    nodes: list[str] = field(default_factory=list)
    drawn: dict = field(default_factory=dict)
    blocked: list[str] = field(default_factory=list)  # requests refused by ``offline``


# viser's client exposes its scene tree and renderer for end-to-end tests (App.tsx).
_NODES_JS = "() => window.__viserSceneTree ? Object.keys(window.__viserSceneTree.getState()) : []"
_DRAWN_JS = "() => { const t = window.__viserTestpoints; return t ? {...t.rendererInfo.render} : {}; }"


def capture(
    url: str,
    out: str | Path,
    wait_for: tuple[str, ...] = (),
    settle_s: float = 1.0,
    settle_timeout_s: float = 20.0,
    timeout_s: float = 60.0,
    size: tuple[int, int] = (1280, 800),
    offline: bool = False,
) -> PageReport:
    """Load ``url`` (``http://...`` or ``file://...``), wait until the client holds the scene nodes
    ``wait_for`` (e.g. ``/frame/cloud``), then until the page has stopped changing (two screenshots
    ``settle_s`` apart are the same; textures and software WebGL take longer on a busy machine,
    so no fixed wait is enough) or ``settle_timeout_s`` has passed (a recording plays, so its page
    never stops changing), and write that PNG screenshot to ``out``. ``offline``: refuse every
    request that leaves the page's own origin (a ``file://`` page then gets nothing from any
    server) and list them in ``blocked``."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        raise VIHEError("taking a screenshot needs playwright: pip install 'vihe[dev]'") from exc
    executable = find_chromium()
    if executable is None:
        raise VIHEError("no Chromium found (install Debian's chromium package, or set VIHE_CHROMIUM)")
    report = PageReport(Path(out))
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=executable, args=list(CHROMIUM_ARGS))
        try:
            page = browser.new_page(viewport={"width": size[0], "height": size[1]})

            def on_console(message) -> None:
                report.console.append(f"{message.type}: {message.text}")
                if message.type == "error":
                    report.errors.append(message.text)

            page.on("console", on_console)
            page.on("pageerror", lambda exc: report.errors.append(f"uncaught: {exc}"))
            if offline:
                origin = url.split("/")[2] if "://" in url and not url.startswith("file:") else None

                def refuse_outside(route) -> None:
                    target = route.request.url
                    local = target.startswith(("file:", "data:", "blob:")) or (
                        origin is not None and target.split("/")[2] == origin
                    )
                    if local:
                        route.continue_()
                    else:
                        report.blocked.append(target)
                        route.abort()

                page.route("**/*", refuse_outside)
            page.goto(url, wait_until="load", timeout=timeout_s * 1000)
            if wait_for:
                names = json.dumps(list(wait_for))
                page.wait_for_function(
                    f"() => {{ const t = window.__viserSceneTree; if (!t) return false; "
                    f"const s = t.getState(); return {names}.every((n) => n in s); }}",
                    timeout=timeout_s * 1000,
                )
            report.screenshot.parent.mkdir(parents=True, exist_ok=True)
            report.screenshot.write_bytes(_settled_screenshot(page, settle_s, settle_timeout_s))
            report.nodes = page.evaluate(_NODES_JS)
            report.drawn = page.evaluate(_DRAWN_JS)
        finally:
            browser.close()
    return report


def _settled_screenshot(page, settle_s: float, timeout_s: float) -> bytes:
    """The page's PNG once two screenshots ``settle_s`` apart are identical; after ``timeout_s``
    the last one (a page that never settles, a playing recording, still gets a picture)."""
    deadline = time.monotonic() + timeout_s
    page.wait_for_timeout(settle_s * 1000)
    previous = page.screenshot()
    while time.monotonic() < deadline:
        page.wait_for_timeout(settle_s * 1000)
        current = page.screenshot()
        if current == previous:
            return current
        previous = current
    return previous
