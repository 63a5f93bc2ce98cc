"""``vihe view EPISODE [--checkpoint RUN|pretrained] [--frame F] [--port 8080] [--html OUT.html]``:
the 3D viewer (``vihe.viewer``)."""

from __future__ import annotations

import argparse
import socket

from vihe.cli.args import (
    add_device,
    add_episode,
    add_frame,
    add_listen_address,
    add_set,
    check_output_file,
    positive_float,
)
from vihe.errors import VIHEError


def _frames(text: str) -> str | list[int]:
    if text in ("keyframes", "all"):
        return text
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected keyframes, all or comma-separated frames, got {text!r}") from None


def _cmd_view(args: argparse.Namespace) -> int:
    from vihe.data.episodes import open_episode
    from vihe.ports import check_port_free
    from vihe.viewer.app import LiveViewer, write_html
    from vihe.viewer.scene import NOT_STAGED, SceneBuilder

    check_output_file("--html", args.html)
    if args.html is None:  # a taken port is reported before minutes of loading
        check_port_free(args.host, args.port)
    episode = open_episode(args.episode)
    policy = None
    if args.checkpoint:
        if str(args.checkpoint).startswith(("ws://", "wss://")) or args.checkpoint == "oracle":
            # refused by name: making these would connect to a server or start a simulator
            raise VIHEError(f"--checkpoint {args.checkpoint}: {NOT_STAGED}")
        from vihe.policies.factory import make_policy

        policy = make_policy(args.checkpoint, device=args.device or "cpu", overrides=args.set or None)
    elif args.set:
        raise VIHEError("--set changes the checkpoint's config; it needs --checkpoint")
    # With --html a --frame is the one frame written; live, it is where the slider starts.
    frames, also = ([args.frame], None) if args.html and args.frame is not None else (args.frames, args.frame)
    builder = SceneBuilder(episode, policy, args.checkpoint, frames, max_points=args.max_points, also=also)
    if args.html:
        out = write_html(builder, args.html, args.seconds_per_frame)
        print(
            f"wrote {out}: {len(builder.view.frames)} frame(s) {builder.view.frames}; open it in a browser "
            "(no network needed)"
        )
        return 0
    viewer = LiveViewer(builder, args.host, args.port, args.frame)
    if args.host in ("0.0.0.0", "::"):
        remote = f"open http://{socket.gethostname()}:{args.port}"
    else:
        remote = f"ssh -L {args.port}:localhost:{args.port} <this host>, then open http://localhost:{args.port}"
    print(
        f"viewing {episode.path} ({len(builder.view.frames)} frames) at {viewer.url}\n"
        f"  from another machine: {remote}\n  Ctrl-C stops",
        flush=True,
    )
    viewer.serve_forever()
    print("viewer stopped")
    return 0


def add_view_command(sub) -> None:
    p = sub.add_parser("view", help="interactive 3D viewer of an episode and a policy's stages (or one HTML file)")
    add_episode(p, "an episode folder (RLBench, native or simulator recording)")
    p.add_argument(
        "--checkpoint",
        help="also show a policy's stages: a run folder, a checkpoint folder, pretrained, pretrained:rvt",
    )
    add_frame(p, "start at this frame (with --html: show only it)", required=False)
    p.add_argument(
        "--frames",
        type=_frames,
        default="keyframes",
        help="frames offered: keyframes (frame 0 and every keyframe, default), all, or a comma-separated list",
    )
    add_listen_address(p, 8080, host_help="address to listen on (default 127.0.0.1)", port_help="port (default 8080)")
    p.add_argument("--html", help="write one self-contained HTML file instead of serving")
    p.add_argument("--seconds-per-frame", type=positive_float, default=2.0, help="--html timeline: seconds per frame")
    p.add_argument("--max-points", type=int, default=60_000, help="cloud points drawn per frame (default 60000)")
    add_device(p, default="cpu")
    add_set(p, help="override a key of the checkpoint's config for acting, e.g. inference_stages=2")
    p.set_defaults(func=_cmd_view)
