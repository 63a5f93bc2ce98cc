"""``vihe train``, ``vihe evaluate-offline`` and ``vihe predict``: parse, call the library, print."""

from __future__ import annotations

import argparse
import json
import sys

from vihe.cli.args import (
    add_cache,
    add_checkpoint,
    add_data,
    add_device,
    add_episode,
    add_frame,
    add_json_output,
    add_out,
    add_set,
    check_output_file,
    positive_int,
)
from vihe.errors import VIHEError


def _cmd_train(args: argparse.Namespace) -> int:
    from vihe.training.loop import train

    if args.init is not None:
        if args.resume:
            raise VIHEError("--init starts a new run from other weights; --resume continues this one: give one")
        args.set = [*args.set, f"training.init_from={args.init}"]
    if args.resume and args.config is None:
        from pathlib import Path

        from vihe.checkpoint import resolve_checkpoint

        if not (Path(args.out) / "latest").is_file():
            raise VIHEError(f"--resume: {args.out} holds no checkpoint to continue (no 'latest' file)")
        from vihe.training.config import load_run_config

        config = load_run_config(resolve_checkpoint(args.out), args.set)
    else:
        from vihe.training.loop import load_training_config

        config, declared = load_training_config(args.config or "cpu-small", args.data, args.set)
        if declared:
            print(f"settings the data declares (--set wins): {' '.join(declared)}")
    try:
        summary = train(
            config,
            args.data,
            args.out,
            args.steps,
            resume=args.resume,
            val_data=args.val_data,
            cache_dir=args.cache,
            device=args.device,
            max_minutes=args.max_minutes,
            progress=not args.no_progress,
        )
    except KeyboardInterrupt:
        print(_interrupted_message(args), file=sys.stderr)
        return 130  # 128 + SIGINT, as a shell reports it
    import torch.distributed as dist

    if not dist.is_initialized() or dist.get_rank() == 0:
        print(
            f"trained {summary.steps} steps ({summary.samples_per_second:.2f} samples/s, final loss "
            f"{summary.final_loss:.4f})"
        )
        print(f"run folder: {summary.run_dir} (TensorBoard: tensorboard --logdir {summary.run_dir}/tensorboard)")
        if summary.validation:
            from vihe.evaluation.offline import format_report

            print(format_report(summary.validation))
    return 0


def _resume_command(args: argparse.Namespace) -> str:
    """The ``vihe train ... --resume`` command that continues the run ``args`` started."""
    import shlex

    words = ["vihe", "train", "--data", *args.data]
    if args.val_data:
        words += ["--val-data", *args.val_data]
    if args.config:
        words += ["--config", args.config]
    for item in args.set:
        words += ["--set", item]
    words += ["--steps", str(args.steps), "--out", args.out]
    for flag, value in (("--cache", args.cache), ("--device", args.device), ("--max-minutes", args.max_minutes)):
        if value is not None:
            words += [flag, str(value)]
    if args.no_progress:
        words.append("--no-progress")
    return shlex.join([*words, "--resume"])


def _interrupted_message(args: argparse.Namespace) -> str:
    """Where an interrupted ``vihe train`` stopped (its last complete checkpoint) and how to go on."""
    from pathlib import Path

    latest = Path(args.out) / "latest"
    name = latest.read_text().strip() if latest.is_file() else None
    if name is None:
        command = _resume_command(args).removesuffix(" --resume")
        return f"vihe train: interrupted before the first checkpoint; nothing to resume. Start again with:\n  {command}"
    step = int(name.rsplit("_", 1)[-1]) if name.rsplit("_", 1)[-1].isdigit() else name
    return (
        f"vihe train: interrupted; the last checkpoint is step {step} ({Path(args.out) / 'checkpoints' / name}). "
        f"Resume with:\n  {_resume_command(args)}"
    )


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from vihe.evaluation.offline import evaluate_offline, format_report
    from vihe.io import write_json
    from vihe.policies.factory import make_policy
    from vihe.training.loop import load_datasets

    check_output_file("--json", args.json)
    policy = make_policy(args.checkpoint, device=args.device, overrides=args.set)
    if args.stages and args.stages > policy.config.num_stages:
        raise VIHEError(
            f"--stages {args.stages}: {args.checkpoint} was trained with {policy.config.num_stages} stage(s)"
        )
    dataset = load_datasets(policy.config, args.data, args.cache, keyframes_only=True)
    report = evaluate_offline(policy, dataset, batch_size=args.batch_size, num_stages=args.stages)
    report["checkpoint"] = str(args.checkpoint)
    print(format_report(report))
    if args.json:
        write_json(args.json, report)
        print(f"wrote {args.json}")
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from vihe.data.episodes import open_episode
    from vihe.evaluation.prediction_sheet import prediction_sheet
    from vihe.policies.factory import make_policy

    check_output_file("--out", args.out)
    policy = make_policy(args.checkpoint, device=args.device, overrides=args.set)
    sheet = prediction_sheet(policy, open_episode(args.episode), args.frame, args.instruction)
    sheet.save(args.out)
    print(json.dumps(sheet.summary(), indent=2))
    print(f"wrote {args.out}")
    return 0


def add_policy_commands(sub) -> None:
    p = sub.add_parser("train", help="train a VIHE (or RVT-baseline) policy on RLBench-format episodes")
    add_data(p)
    p.add_argument("--val-data", nargs="+", help="held-out episodes validated every training.val_every steps")
    p.add_argument("--config", help="cpu-small | paper | rvt | rvt-small | a config JSON (default cpu-small)")
    add_set(p)
    p.add_argument("--steps", type=int, required=True, help="optimisation steps (the schedule's length)")
    add_out(p, "run folder (checkpoints, TensorBoard events, summary)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    p.add_argument(
        "--init",
        metavar="POLICY",
        help="start from these weights (pretrained[:name], a run or checkpoint folder) where they fit; "
        "the same as --set training.init_from=POLICY",
    )
    p.add_argument("--max-minutes", type=float, help="stop (and checkpoint) after this much wall time")
    add_cache(p, "preprocessing cache folder (default $VIHE_CACHE_DIR or ~/.cache/vihe/samples)")
    add_device(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("evaluate-offline", help="per-stage keyframe errors of a checkpoint on recorded episodes")
    add_checkpoint(p)
    add_data(p)
    add_json_output(p)
    p.add_argument("--stages", type=int, choices=(1, 2, 3), help="run this many stages (default: all trained)")
    p.add_argument("--batch-size", type=positive_int, default=4)
    add_set(p)
    add_cache(p)
    add_device(p)
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("predict", help="draw every stage's views, heatmaps and predicted gripper for one frame")
    add_checkpoint(p)
    add_episode(p, "an episode folder (RLBench or vihe's native format)")
    add_frame(p)
    p.add_argument("--instruction", help="default: the episode's first instruction")
    add_out(p, "PNG of the stages")
    add_set(p)
    add_device(p)
    p.set_defaults(func=_cmd_predict)
