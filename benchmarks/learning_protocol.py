"""The fixed offline learning protocol: does a change make VIHE learn better?

Train ``cpu-small`` (plus ``--set`` overrides) on RLBench open_drawer episodes 0-3, evaluate the
acting path on the keyframes of the unseen episodes 4-5, and record per-stage errors. Every
variant uses the same data, steps, seed and evaluation, so rows are comparable; results merge
into one JSON keyed by variant name, and a variant already there is skipped (resumable).

    .venv/bin/python -m benchmarks.learning_protocol --variant NAME [--set key=value ...] \
        [--config cpu-small] [--steps 400] [--json benchmarks/results/learning_protocol.json] [--resume]

``--resume`` continues a variant's stopped run (its ``train_minutes`` are then the resumed part's,
and the row says from which step).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

from benchmarks.common import EPISODES, write_json

TRAIN = [0, 1, 2, 3]
TEST = [4, 5]


def _code_version() -> str:
    """The commit the row ran on (``+`` when the working tree had changes)."""
    import subprocess

    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+" if dirty else "")


def policy_step(run: Path) -> int:
    from vihe.checkpoint import resolve_checkpoint

    return int(resolve_checkpoint(run).name.rsplit("_", 1)[-1])


def protocol_datasets(config, test: list[int] | tuple[int, ...] = tuple(TEST)) -> tuple:
    """``(keyframe decisions, every sample start)`` of the test episodes, as ``config`` samples them."""
    from vihe.training.loop import load_datasets

    episodes = [EPISODES / f"episode{i}" for i in test]
    return (
        load_datasets(config, episodes, None, keyframes_only=True, progress=False),
        load_datasets(config, episodes, None, progress=False),
    )


def evaluate_protocol(policy, datasets: tuple | None = None) -> dict:
    """The protocol's evaluation of ``policy``: per-stage errors on the keyframe decisions of the
    test episodes, and under ``all_frames`` on every sample start of them (as in training: more
    decisions, so less noise than the keyframes alone). ``datasets``: :func:`protocol_datasets`
    (built here from the policy's config when not given; pass them to evaluate many checkpoints)."""
    from vihe.evaluation.offline import evaluate_offline

    keyframes, every = datasets or protocol_datasets(policy.config)
    report = evaluate_offline(policy, keyframes, progress=False)
    report["all_frames"] = evaluate_offline(policy, every, progress=False)
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", required=True, help="row name in the results")
    parser.add_argument("--config", default="cpu-small")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--train", type=int, nargs="+", default=TRAIN, help="training episode numbers")
    parser.add_argument("--test", type=int, nargs="+", default=TEST, help="evaluation episode numbers")
    parser.add_argument("--out", default=str(REPO / "outputs" / "learning_protocol"))
    parser.add_argument("--json", default=str(REPO / "benchmarks" / "results" / "learning_protocol.json"))
    parser.add_argument("--force", action="store_true", help="rerun a variant already in the results")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the variant's half-trained run folder (bit-exact) instead of starting it again",
    )
    parser.add_argument(
        "--evaluate-run",
        default=None,
        help="no training: evaluate this run folder of the same protocol (e.g. with --act-set)",
    )
    parser.add_argument("--act-set", action="append", default=[], metavar="KEY=VALUE", help="config change for acting")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument(
        "--keep-every", type=int, default=0, help="keep the checkpoints at multiples of this (offline_curve.py)"
    )
    parser.add_argument(
        "--ad-hoc",
        action="store_true",
        help="a row outside the file's protocol (e.g. the sanity settings): it records its own "
        "steps and episodes and leaves the file's protocol alone",
    )
    args = parser.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)

    from vihe.training.config import load_train_config
    from vihe.training.loop import train

    path = Path(args.json)
    results = json.loads(path.read_text()) if path.is_file() else {"protocol": {}, "variants": {}}
    if args.variant in results["variants"] and not args.force:
        print(f"{args.variant}: already in {path} (--force reruns it)")
        return
    protocol = {
        "data": str(EPISODES),
        "train": args.train,
        "test": args.test,
        "steps": args.steps,
        "evaluation": "keyframe samples of the test episodes, acting path; "
        "all_frames: every sample start (frame_stride) of the test episodes",
    }
    old = results.get("protocol", {})
    mine = (args.steps, args.train, args.test)
    if not args.ad_hoc:
        if old and (old.get("steps"), old.get("train"), old.get("test")) != mine:
            sys.exit(
                f"{path}: holds rows of another protocol ({old.get('steps')} steps, train {old.get('train')}, "
                f"test {old.get('test')}); pass another --json, or --ad-hoc"
            )
        results["protocol"] = protocol
    from vihe.policies.vihe.policy import VIHEPolicy

    code = _code_version()  # at the start: the tree may change while a row trains
    if args.evaluate_run:  # a trained row, acted with other settings: the training figures are that row's
        run, summary, minutes = Path(args.evaluate_run), None, None
    else:
        config = load_train_config(args.config, args.set)
        run = Path(args.out) / args.variant
        resume = args.resume and (run / "latest").is_file()
        if run.exists() and not resume:
            import shutil

            shutil.rmtree(run)
        t0 = time.perf_counter()
        summary = train(
            config,
            [EPISODES / f"episode{i}" for i in args.train],
            run,
            args.steps,
            resume=resume,
            progress=False,
            keep_every=args.keep_every,
        )
        minutes = (time.perf_counter() - t0) / 60
    policy = VIHEPolicy.from_pretrained(run, overrides=args.act_set)
    report = evaluate_protocol(policy, protocol_datasets(policy.config, args.test))
    row = {
        "code": code,
        "config": args.config,
        "set": args.set,
        "steps": summary.steps if summary else policy_step(run),
        "train_minutes": round(minutes, 2) if minutes is not None else None,
        **({"resumed_from_step": summary.start_step} if summary and summary.start_step else {}),
        "samples_per_second": round(summary.samples_per_second, 2) if summary else None,
        "final_loss": summary.final_loss if summary else None,
        **({"evaluated_run": str(run), "act_set": args.act_set} if args.evaluate_run or args.act_set else {}),
        **({"train": args.train, "test": args.test} if args.ad_hoc else {}),
        **report,
    }
    kept = results.get("protocol", protocol)
    results = json.loads(path.read_text()) if path.is_file() else {"variants": {}}  # another run may have added rows
    results["protocol"] = kept
    results["variants"][args.variant] = row
    write_json(path, results)
    stages = [k for k in report if k.startswith("stage")]
    print(
        f"{args.variant}: "
        + "  ".join(
            f"{s}: {report[s]['trans_err_cm_median']:.1f} cm / {report[s]['rot_err_deg_mean']:.1f} deg / "
            f"{report[s]['within_1cm_10deg']:.2f}"
            for s in stages
        )
        + (f"  ({minutes:.1f} min)" if minutes is not None else "")
    )
    every = report["all_frames"]
    print(
        f"  all {every['samples']} sample starts: "
        + "  ".join(
            f"{s}: {every[s]['trans_err_cm_median']:.1f} cm / {every[s]['rot_err_deg_mean']:.1f} deg" for s in stages
        )
    )


if __name__ == "__main__":
    main()
