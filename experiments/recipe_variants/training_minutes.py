"""Minutes a recipe run actually trained, from its TensorBoard events, for runs whose sittings
were paused (SIGSTOP while an evaluation or CI had the cores): ``--max-minutes`` and the recipe's
``training[].minutes`` count wall-clock time, pauses included.

    .venv/bin/python -m experiments.recipe_variants.training_minutes RUN_DIR --json benchmarks/results/recipe_<x>.json

Per sitting (one events file each, in order) it sums the wall-clock intervals between logged
steps, and counts an interval longer than ``--gap`` times the sitting's median as one median
interval (a pause, not training). Writes ``active_minutes`` beside ``minutes`` in each of the
JSON's ``training`` entries (atomically) and prints the table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import markdown_table, write_json


def sitting_minutes(wall_times: list[float], gap: float) -> tuple[float, float]:
    """``(active, paused)`` minutes of one sitting from the wall times of its logged steps."""
    import numpy as np

    t = np.sort(np.asarray(wall_times, dtype=float))
    if t.size < 2:
        return 0.0, 0.0
    d = np.diff(t)
    typical = float(np.median(d))
    paused = d > gap * typical
    return float(d[~paused].sum() + paused.sum() * typical) / 60, float((d[paused] - typical).sum()) / 60


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path)
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--gap", type=float, default=10.0)
    args = parser.parse_args()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted((args.run / "tensorboard").glob("events.out.tfevents.*"))
    results = json.loads(args.json.read_text())
    sittings = results.get("training", [])
    if len(files) != len(sittings):
        raise SystemExit(f"{args.run}: {len(files)} events files, {args.json}: {len(sittings)} sittings")
    rows = []
    for path, sitting in zip(files, sittings, strict=True):
        events = EventAccumulator(str(path), size_guidance={"scalars": 0})
        events.Reload()
        tag = "train/loss" if "train/loss" in events.Tags()["scalars"] else events.Tags()["scalars"][0]
        active, paused = sitting_minutes([e.wall_time for e in events.Scalars(tag)], args.gap)
        sitting["active_minutes"] = round(active, 2)
        rows.append(
            {
                "to step": sitting["steps"],
                "wall min": sitting["minutes"],
                "active min": f"{active:.1f}",
                "paused min": f"{paused:.1f}",
            }
        )
    write_json(args.json, results)
    total = sum(s["active_minutes"] for s in sittings)
    print(markdown_table(rows, list(rows[0])) + f"\nactive training: {total:.1f} min; wrote {args.json}")


if __name__ == "__main__":
    main()
