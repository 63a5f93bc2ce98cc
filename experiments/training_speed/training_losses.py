"""Training losses of runs side by side, averaged over windows of steps, from their TensorBoard
events (the scalars ``train`` logs): a cheap first look at whether a switch learns as fast as the
preset, long before a closed-loop evaluation.

    .venv/bin/python -m experiments.training_speed.training_losses --runs k3=outputs/recipe-v2/run-cpu-small-d40-10000 \
        k1=outputs/recipe-v2/run-cpu-small-d40-10000-k1 [--window 1000] [--tags train/loss ...] [--json OUT]

A resumed run writes one events file per sitting; a step logged twice (a sitting that died after
its last checkpoint and was resumed from it) keeps its latest value.
"""

from __future__ import annotations

import argparse
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import markdown_table, write_json

DEFAULT_TAGS = ["train/loss", "train/stage0/translation", "train/stage2/translation", "train/stage0/rotation"]


def scalar_series(run: Path, tags: list[str]) -> dict[str, dict[int, float]]:
    """``tag -> {step: value}`` over all of a run's events files (each read once), in file order."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted((run / "tensorboard").glob("events.out.tfevents.*"), key=lambda p: p.stat().st_mtime)
    if not files:
        raise SystemExit(f"{run}: no TensorBoard events under {run / 'tensorboard'}")
    series: dict[str, dict[int, float]] = {tag: {} for tag in tags}
    for path in files:
        events = EventAccumulator(str(path), size_guidance={"scalars": 0})
        events.Reload()
        logged = set(events.Tags()["scalars"])
        for tag in tags:
            if tag in logged:
                series[tag].update({e.step: e.value for e in events.Scalars(tag)})
    return series


def window_means(series: dict[int, float], window: int) -> dict[int, float]:
    """Mean of the values logged in steps ``(end - window, end]``, keyed by ``end``, for the whole
    windows up to the last logged step."""
    last = max(series, default=0)
    sums: dict[int, list[float]] = {}
    for step, value in series.items():
        end = -(-step // window) * window  # the window's end step
        if end <= last:
            sums.setdefault(end, []).append(value)
    return {end: sum(v) / len(v) for end, v in sorted(sums.items())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="+", required=True, help="NAME=RUN_FOLDER ...")
    parser.add_argument("--tags", nargs="+", default=DEFAULT_TAGS)
    parser.add_argument("--window", type=int, default=1000)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if args.window < 1:
        parser.error(f"--window: expected >= 1, got {args.window}")
    runs = {}
    for item in args.runs:
        name, sep, folder = item.partition("=")
        if not sep or not name or not folder:
            parser.error(f"--runs: expected NAME=RUN_FOLDER, got {item!r}")
        if not Path(folder).is_dir():
            parser.error(f"--runs: {folder} is not a folder")
        runs[name] = Path(folder)
    series = {name: scalar_series(run, args.tags) for name, run in runs.items()}
    means = {tag: {name: window_means(series[name][tag], args.window) for name in runs} for tag in args.tags}
    for tag, per_run in means.items():
        ends = sorted({end for m in per_run.values() for end in m})
        rows = [
            {
                "steps": f"{end - args.window + 1}-{end}",
                **{n: f"{m[end]:.3f}" if end in m else "-" for n, m in per_run.items()},
            }
            for end in ends
        ]
        print(f"\n{tag} (mean per window)\n" + (markdown_table(rows, list(rows[0])) if rows else "no values"))
    if args.json:
        payload = {"runs": {n: str(p) for n, p in runs.items()}, "window": args.window, "means": means}
        write_json(args.json, payload)


if __name__ == "__main__":
    main()
