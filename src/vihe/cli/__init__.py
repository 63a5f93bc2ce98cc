"""The ``vihe`` command line: parse, call the library, print. No logic lives here."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vihe.cli.args import add_device, add_tasks, positive_int
from vihe.errors import VIHEError


# ------------------------------------------------------------------------------------- inspect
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


# -------------------------------------------------------------------------------------- render
def _cmd_render(args: argparse.Namespace) -> int:
    from vihe.data.episodes import open_episode
    from vihe.rendering.rigs import RigConfig
    from vihe.rendering.stage_views import describe, render_episode_frame

    rig = RigConfig(
        image_size=args.image_size,
        zoom=args.zoom,
        rotate_with_gripper=not args.fixed_rotation,
        in_hand_placement=args.placement,
        in_hand_frame=args.in_hand_frame,
        splat_radius=args.splat_radius,
    )
    written, notes = render_episode_frame(
        open_episode(args.episode),
        args.frame,
        args.stage,
        rig,
        args.out,
        npz=args.npz,
        pose=args.pose,
        bounds=args.bounds,
        cameras=args.cameras,
        keyframe_thresholds=(args.stopping_delta, args.stopped_buffer),
        device=args.device,
    )
    print("\n".join(notes + describe(written)))
    return 0


# ---------------------------------------------------------------------------------- quickstart
def _cmd_quickstart(args: argparse.Namespace) -> int:
    import importlib.util

    if args.device is None:
        import torch

        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    mode = args.mode
    if mode == "auto":
        mode = "sim" if importlib.util.find_spec("mani_skill") is not None else "rlbench"
        if mode == "rlbench":
            print(
                "the sim extra (ManiSkill3) is not installed, so this runs the offline RLBench quickstart; "
                "`bash scripts/setup.sh` installs it (VIHE_SIM=0 skips it)"
            )
    return _quickstart_sim(args) if mode == "sim" else _quickstart_rlbench(args)


def _quickstart_sim(args: argparse.Namespace) -> int:
    from vihe.sim.quickstart import evaluate_shipped, run_pipeline

    tasks = args.tasks
    shipped = None
    if args.shipped_episodes:
        shipped = evaluate_shipped(
            args.out,
            tasks,
            args.shipped_episodes,
            videos=not args.no_video,
            device=args.device,
            max_keyframe_steps=args.max_keyframe_steps,
        )
    result = run_pipeline(
        args.out,
        tasks=tasks,
        demos_per_task=args.demos,
        train_minutes=args.train_minutes,
        eval_episodes=args.eval_episodes,
        workers=args.workers,
        videos=not args.no_video,
        device=args.device,
        max_steps=args.max_steps,
        max_keyframe_steps=args.max_keyframe_steps,
    )
    if shipped is not None:
        rates = ", ".join(f"{t} {r['success']:.2f}" for t, r in shipped["tasks"].items())
        print(f"shipped policy: {rates} (videos {shipped['videos']})")
        print(
            f"freshly trained ({result.train_steps} steps, {result.train_minutes:.1f} min): "
            + ", ".join(f"{t} {r['success']:.2f}" for t, r in result.report["tasks"].items())
        )
    print(f"done: run folder {result.run} (checkpoints, TensorBoard events in {result.run / 'tensorboard'})")
    print(f"      success table {result.report_path}")
    print(f"      stage pictures {result.stages_png}")
    if result.videos is not None:
        print(f"      videos {result.videos}/<task>/seed<S>.mp4")
    print(f"      demonstrations {result.demos}")
    return 0


def _quickstart_rlbench(args: argparse.Namespace) -> int:
    from vihe.quickstart import run_rlbench_quickstart

    run_rlbench_quickstart(args.out, args.episode, args.image_size, args.train_steps, args.device)
    return 0


# ---------------------------------------------------------------------------------------- main
def _keyframe_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--stopping-delta", type=float, default=0.1, help="keyframes: joint velocity tolerance of a stop (default 0.1)"
    )
    p.add_argument("--stopped-buffer", type=int, default=4, help="keyframes: frames between two stops (default 4)")


def build_parser() -> argparse.ArgumentParser:
    from vihe import __version__

    parser = argparse.ArgumentParser(prog="vihe", description="VIHE policies: data, rendering, training, evaluation.")
    parser.add_argument("--version", action="version", version=f"vihe {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("inspect", help="summarise an RLBench episode or task folder")
    p.add_argument("path", help="an episode folder, or a task/variation folder holding episodes")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    _keyframe_options(p)
    p.set_defaults(func=_cmd_inspect)

    p = sub.add_parser("render", help="render the 5 orthographic views of a frame to a contact sheet")
    p.add_argument("episode", help="an RLBench episode folder")
    p.add_argument("--frame", type=int, required=True, help="frame index")
    p.add_argument("--stage", type=int, choices=(0, 1, 2), default=0, help="0: workspace views, 1-2: in-hand views")
    p.add_argument(
        "--pose",
        type=float,
        nargs=7,
        metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
        help="in-hand rig pose (default: the gripper pose of the next keyframe)",
    )
    p.add_argument("--image-size", type=positive_int, default=110, help="pixels per side (default 110)")
    p.add_argument("--splat-radius", type=int, default=1, help="point sprite radius in pixels (default 1)")
    p.add_argument("--zoom", type=float, default=2.0, help="in-hand zoom per stage (1 = no zoom)")
    p.add_argument("--fixed-rotation", action="store_true", help="in-hand rig keeps world axes")
    p.add_argument(
        "--placement", choices=("inside_out", "outside_in"), default="inside_out", help="in-hand camera placement"
    )
    p.add_argument(
        "--in-hand-frame",
        choices=("approach", "gripper"),
        default="approach",
        help="approach: the in-hand top view looks along the fingers; gripper: the unturned gripper frame",
    )
    p.add_argument(
        "--cameras",
        nargs="+",
        help="cameras fused into the point cloud (default: the episode's declared cameras, else RLBench's)",
    )
    p.add_argument(
        "--bounds",
        type=float,
        nargs=6,
        help="workspace bounds x0 y0 z0 x1 y1 z1 (default: the episode's declared workspace, else RLBench's)",
    )
    add_device(p, default="cpu")
    p.add_argument("--out", required=True, help="contact sheet PNG")
    p.add_argument("--npz", help="also save images (5, 7, H, W), mask and camera parameters")
    _keyframe_options(p)
    p.set_defaults(func=_cmd_render)

    p = sub.add_parser(
        "quickstart",
        help="demonstrations -> training -> closed-loop success in simulation "
        "(or, with --mode rlbench, the offline pipeline on an RLBench episode)",
    )
    p.add_argument(
        "--mode",
        choices=("auto", "sim", "rlbench"),
        default="auto",
        help="auto (default): sim when the sim extra is installed, else rlbench",
    )
    add_device(p)
    p.add_argument("--out", default="outputs/quickstart", help="output folder (default outputs/quickstart)")
    g = p.add_argument_group("sim mode")
    add_tasks(g, default="PickCube-v1,PushCube-v1")
    g.add_argument("--demos", type=positive_int, default=10, help="expert demonstrations per task (default 10)")
    g.add_argument(
        "--max-steps",
        type=positive_int,
        default=800,
        help="training steps (default 800, about 10 min on 2 CPU cores; the LR schedule spans them)",
    )
    g.add_argument("--train-minutes", type=float, default=20.0, help="training time cap in minutes (default 20)")
    g.add_argument("--eval-episodes", type=positive_int, default=5, help="evaluation episodes per task (default 5)")
    g.add_argument(
        "--shipped-episodes",
        type=int,
        default=3,
        help="first evaluate the shipped policy on this many unseen seeds per task (default 3; 0 skips it)",
    )
    g.add_argument(
        "--max-keyframe-steps",
        type=positive_int,
        default=12,
        help="keyposes per evaluation episode at most (default 12)",
    )
    g.add_argument("--workers", type=positive_int, default=2, help="demonstration worker processes (default 2)")
    g.add_argument("--no-video", action="store_true", help="no evaluation videos")
    g = p.add_argument_group("rlbench mode")
    g.add_argument(
        "--episode", help="an RLBench episode (default: the first under $VIHE_RLBENCH_DATA, else a synthetic scene)"
    )
    g.add_argument("--image-size", type=positive_int, default=110)
    g.add_argument(
        "--train-steps",
        type=int,
        default=200,
        help="then train cpu-small this many steps on the episode's task and evaluate it (0: render only)",
    )
    p.set_defaults(func=_cmd_quickstart)

    from vihe.cli.policy import add_policy_commands

    add_policy_commands(sub)
    from vihe.cli.sim import add_sim_commands

    add_sim_commands(sub)
    from vihe.cli.serve import add_import_command, add_serve_command

    add_serve_command(sub)
    add_import_command(sub)
    from vihe.cli.view import add_view_command

    add_view_command(sub)
    return parser


# Library parameters set from a flag of another name (the flag is --<dest with dashes>).
DEST_OF_PARAM = {"overrides": "set"}


def flag_message(exc: VIHEError, args: argparse.Namespace) -> str:
    """The error as the command line says it: a message that starts with a library parameter
    this command sets from a flag starts with that flag instead."""
    message, param = str(exc), getattr(exc, "param", None)
    dest = DEST_OF_PARAM.get(param, param)
    if param and hasattr(args, dest) and message.startswith(param):
        return "--" + dest.replace("_", "-") + message[len(param) :]
    return message


def main(argv: list[str] | None = None) -> int:
    import logging

    # The library logs (vihe.*); the command line shows its notes as plain lines on stderr.
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except VIHEError as exc:
        print(f"vihe {args.command}: error: {flag_message(exc, args)}", file=sys.stderr)
        return 2
