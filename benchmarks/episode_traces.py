"""How closed-loop episodes fail, from the per-decision traces (``keyposes``) of an evaluation.

    .venv/bin/python benchmarks/episode_traces.py RESULT.json [--evaluation step_5800] [--json OUT]

``RESULT.json`` is a ``vihe sim eval --json`` report or a ``benchmarks/recipe.py`` result (pick
the checkpoint with ``--evaluation``; default: the latest step). Per task, over its failed
episodes: how many ended with the policy asking for the same keypose again and again (the last
three decisions within 1 cm and 5 degrees, same gripper state: stuck, the scene no longer changes
its answer), how many had a move fail (IK or planning), the first decision after which the
policy repeats itself, which of the task's own flags (``is_grasped``, ``is_obj_placed``, ...)
were ever true, and the task's distances and angles at the end and at their best.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.common import markdown_table, write_json

SAME_MM, SAME_DEG = 10.0, 5.0


def same_keypose(a: dict, b: dict) -> bool:
    """Two decisions ask for the same thing: positions within 1 cm, orientations within 5 deg, same gripper."""
    pa, pb = np.asarray(a["pose"]), np.asarray(b["pose"])
    if a["open"] != b["open"] or np.linalg.norm(pa[:3] - pb[:3]) * 1e3 > SAME_MM:
        return False
    dot = min(1.0, abs(float(np.dot(pa[3:] / np.linalg.norm(pa[3:]), pb[3:] / np.linalg.norm(pb[3:])))))
    return np.degrees(2 * np.arccos(dot)) <= SAME_DEG


def repeats_from(trace: list[dict]) -> int | None:
    """The decision (1-based) from which every later one repeats its predecessor; None if the
    last three decisions are not all the same keypose."""
    if len(trace) < 3 or not all(same_keypose(trace[i - 1], trace[i]) for i in (-2, -1)):
        return None
    k = len(trace) - 1
    while k > 0 and same_keypose(trace[k - 1], trace[k]):
        k -= 1
    return k + 1


def task_summary(task: str, entry: dict) -> dict:
    """One row per task: counts over its failed episodes, and the task's own measures (flags ever
    true; distances and angles at the end / at their best, medians) in one ``measures`` column."""
    records = entry["records"]
    failed = [r for r in records if not r.get("success") and r.get("keyposes")]
    starts = [repeats_from(r["keyposes"]) for r in failed]
    stuck = [s for s in starts if s is not None]
    measures = []
    keys = sorted({k for r in failed for step in r["keyposes"] for k in step["task_metrics"]} - {"success"})
    for key in keys:
        series = [
            [v for s in r["keyposes"] if isinstance(v := s["task_metrics"].get(key), (int, float))] for r in failed
        ]
        series = [s for s in series if s]
        if not series:
            continue
        if {v for s in series for v in s} <= {0.0, 1.0}:  # a flag: in how many failed episodes ever true
            measures.append(f"{key} ever {sum(1.0 in s for s in series)}/{len(series)}")
        elif "dist" in key or "angle" in key:  # to the goal: at the end and at the episode's best
            end, best = np.median([s[-1] for s in series]), np.median([min(s) for s in series])
            measures.append(f"{key} {end:.3g} (best {best:.3g})")
    return {
        "task": task.removesuffix("-v1"),
        "episodes": len(records),
        "failed": len(failed),
        "decisions (median)": float(np.median([len(r["keyposes"]) for r in failed])) if failed else "-",
        "stuck": len(stuck),
        "stuck from (median)": float(np.median(stuck)) if stuck else "-",
        "a move failed": sum(any(k["status"] != "ok" for k in r["keyposes"]) for r in failed),
        "task's measures, failed episodes (median)": "; ".join(measures) or "-",
    }


def evaluation_of(report: dict, key: str | None = None) -> tuple[str | None, dict]:
    """The evaluation to read: a ``sim eval`` report itself, or a recipe's ``key`` (default: its
    latest plain step)."""
    if "evaluations" not in report:
        return None, report
    steps = [k for k in report["evaluations"] if k.startswith("step_") and "+" not in k]
    key = key or max(steps, key=lambda k: int(k.split("_")[1]), default=None)
    if key not in report["evaluations"]:
        raise SystemExit(f"no evaluation {key!r} (have: {', '.join(report['evaluations'])})")
    return key, report["evaluations"][key]


def has_traces(evaluation: dict) -> bool:
    return any(r.get("keyposes") for t in evaluation.get("tasks", {}).values() for r in t.get("records", []))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("result", type=Path)
    parser.add_argument("--evaluation", help="recipe results: the evaluation key (default: the latest step)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    if not args.result.is_file():
        raise SystemExit(f"{args.result}: no such file")
    try:
        report = json.loads(args.result.read_text())
    except json.JSONDecodeError as exc:
        raise SystemExit(f"{args.result}: not JSON ({exc})") from None
    key, evaluation = evaluation_of(report, args.evaluation)
    if not has_traces(evaluation):
        raise SystemExit(f"{args.result}: its records have no per-decision traces (evaluated before they existed)")
    tasks = evaluation["tasks"]
    rows = [task_summary(task, entry) for task, entry in tasks.items()]
    print(markdown_table(rows, list(rows[0])))
    if args.json:
        write_json(args.json, {"source": str(args.result), "evaluation": key, "tasks": rows})


if __name__ == "__main__":
    main()
