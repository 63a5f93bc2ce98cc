"""``vihe quickstart``: demonstrations -> training -> closed-loop success in simulation, or the
offline pipeline on an RLBench episode (``vihe.sim.quickstart``, ``vihe.quickstart``)."""

from __future__ import annotations

import argparse

from vihe.cli.args import add_device, add_image_size, add_out, add_tasks, positive_int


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


def add_quickstart_command(sub) -> None:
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
    add_out(p, "output folder", default="outputs/quickstart")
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
    add_image_size(g)
    g.add_argument(
        "--train-steps",
        type=int,
        default=200,
        help="then train cpu-small this many steps on the episode's task and evaluate it (0: render only)",
    )
    p.set_defaults(func=_cmd_quickstart)
