"""docs/viewer.png: ``vihe view`` of a simulator demonstration with the shipped policy, as headless
Chromium shows the ``--html`` file (the default camera; the picture cropped to the scene).

    .venv/bin/python scripts/viewer_screenshot.py EPISODE [--frame 0] [--out docs/viewer.png]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from vihe.data.episodes import open_episode
from vihe.policies.factory import make_policy
from vihe.viewer.app import write_html
from vihe.viewer.browser import capture
from vihe.viewer.scene import SceneBuilder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("episode")
    parser.add_argument("--checkpoint", default="pretrained")
    parser.add_argument("--frame", type=int, default=0)
    parser.add_argument("--out", default="docs/viewer.png")
    args = parser.parse_args()
    builder = SceneBuilder(open_episode(args.episode), make_policy(args.checkpoint), args.checkpoint, [args.frame])
    with tempfile.TemporaryDirectory() as tmp:
        html = write_html(builder, Path(tmp) / "view.html")
        shot = Path(tmp) / "page.png"
        report = capture(
            html.as_uri(), shot, wait_for=("/frame/cloud", "/frame/stage2/pose"), size=(1600, 1100), offline=True
        )
        page = np.asarray(Image.open(shot).convert("RGB"))
        # Cropped to the scene: what differs from the white background, leaving out viser's notice
        # about software WebGL (top left) and its corner buttons.
        drawn = np.abs(page.astype(int) - 255).sum(-1) > 30
        drawn[:170, :340] = False
        drawn[:, -80:] = False
        rows, cols = np.flatnonzero(drawn.any(1)), np.flatnonzero(drawn.any(0))
        margin = 20
        box = (max(cols[0] - margin, 0), max(rows[0] - margin, 0), cols[-1] + margin, rows[-1] + margin)
        Image.fromarray(page).crop(box).save(args.out)
    if report.errors:
        raise SystemExit(f"the page logged errors: {report.errors}")
    print(f"wrote {args.out} ({report.drawn})")


if __name__ == "__main__":
    main()
