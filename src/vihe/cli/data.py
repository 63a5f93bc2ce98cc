"""``vihe inspect`` (summarise recorded episodes) and ``vihe import rlbench`` (RLBench episodes into
the native recording format): the commands on recorded episodes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vihe.cli.args import add_cameras, add_keyframe_thresholds


def _cmd_inspect(args: argparse.Namespace) -> int:
    from vihe.data.episodes import episode_keyframes, find_episodes

    path = Path(args.path)
    episodes = find_episodes(path)
    single = len(episodes) == 1 and episodes[0].path.resolve() == path.resolve()
    summaries = [
        {**e.describe(), "keyframes": episode_keyframes(e, args.stopping_delta, args.stopped_buffer)} for e in episodes
    ]
    if args.json:
        print(json.dumps(summaries[0] if single else summaries, indent=2))
        return 0
    header = f"{'episode':<12} {'var':>3} {'frames':>6}  {'keyframes':<24} {'cameras':<44} instruction"
    print(header)
    print("-" * len(header))
    for s in summaries:
        keyframes = ",".join(map(str, s["keyframes"]))
        cameras = ",".join(s["cameras"])
        variation = "-" if s["variation"] is None else s["variation"]
        print(
            f"{Path(s['path']).name:<12} {variation:>3} {s['frames']:>6}  {keyframes:<24} {cameras:<44} "
            f"{s['instructions'][0]}"
        )
    return 0


def add_inspect_command(sub) -> None:
    p = sub.add_parser("inspect", help="summarise an RLBench episode or task folder")
    p.add_argument("path", help="an episode folder, or a task/variation folder holding episodes")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    add_keyframe_thresholds(p)
    p.set_defaults(func=_cmd_inspect)


def _cmd_import(args: argparse.Namespace) -> int:
    from vihe.data.convert import import_rlbench

    written = import_rlbench(
        args.src,
        args.dst,
        frame_stride=args.frame_stride,
        cameras=tuple(args.cameras) if args.cameras else None,
        stopping_delta=args.stopping_delta,
        stopped_buffer=args.stopped_buffer,
    )
    print(f"wrote {len(written)} native episode(s) under {args.dst}")
    return 0


def add_import_command(sub) -> None:
    p = sub.add_parser("import", help="convert episodes into vihe's native recording format")
    formats = p.add_subparsers(dest="format", required=True)
    r = formats.add_parser("rlbench", help="PerAct/RLBench episodes (an episode, task or dataset folder)")
    r.add_argument("src", help="RLBench episodes: an episode, task or dataset folder")
    r.add_argument("dst", help="output folder (the same relative layout)")
    r.add_argument(
        "--frame-stride",
        type=int,
        default=1,
        help="images at every frame (1, default) or at the keyframes and every n-th frame (what training reads)",
    )
    add_cameras(r, "a subset of cameras (default: all)")
    add_keyframe_thresholds(
        r, "keyframe heuristic: joint velocity of a stop", "keyframe heuristic: frames between stops"
    )
    r.set_defaults(func=_cmd_import)
