"""How closed-loop episodes fail, from the per-decision traces (``keyposes``) of an evaluation.

    .venv/bin/python -m benchmarks.episode_traces RESULT.json [--evaluation step_5800] [--demos DIR] [--json OUT]
    .venv/bin/python -m benchmarks.episode_traces RESULT.json --expert DIR   # where failures leave the expert
    .venv/bin/python -m benchmarks.episode_traces REPORT.json --split   # traces out of a sim eval report

``RESULT.json`` is a ``vihe sim eval --json`` report or a ``benchmarks/recipe.py`` result (pick
the checkpoint with ``--evaluation``; default: the latest step; the recipe keeps the traces
gzipped beside its JSON, ``traces/<json stem>/<step>__<task>.json.gz``). ``--split`` does the same
for a sim eval report (``traces/<json stem>/eval__<task>.json.gz``, the report rewritten without
them: a ten-task report is ~1.5 MB of JSON with its traces), which is then read back the same way.
Per task, over its failed episodes: how many ended with the policy asking for the same keypose
again and again (the last three decisions within 1 cm and 5 degrees, same gripper state: stuck,
the scene no longer changes its answer), how many had a move fail (IK or planning), the first decision after which the
policy repeats itself, how far the decision after the first grasp turns the gripper (over every
episode), which of the task's own flags (``is_grasped``, ``is_obj_placed``, ...)
were ever true, and the task's distances and angles at the end and at their best.

``--expert DIR`` (``vihe sim generate --out DIR`` demonstrations: ``DIR/<task>/episodes/episode<seed>``)
compares each failed episode with the expert demonstration of its task and seed, decision k with
the expert's k-th keyframe: the first decision whose position is more than 2 cm or orientation more
than 10 degrees from it, or whose gripper state differs, is where the policy departs from the
expert. Per task: the episodes compared, the median first departure, how many departed on
position / rotation / gripper (an episode counts under each that tripped), how many never
departed within the shorter of the two, and the failed episodes without a demonstration of their
seed; per episode (JSON ``departures``): the decision, its errors, the causes and both lengths.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

from benchmarks.common import markdown_table, write_json

SAME_MM, SAME_DEG = 10.0, 5.0
DEPART_CM, DEPART_DEG = 2.0, 10.0
"""Beyond these (or with the other gripper state) a decision departs from the expert's keyframe:
twice the tolerances within which two decisions are the same keypose (``SAME_MM``, ``SAME_DEG``)."""


def turn_deg(a: dict, b: dict) -> float:
    """The rotation between two decisions' orientations (xyzw quaternions), degrees."""
    import torch

    from vihe.geometry.se3 import quat_angle, quat_normalize

    qa, qb = (quat_normalize(torch.tensor(k["pose"][3:], dtype=torch.float64)) for k in (a, b))
    return float(np.degrees(quat_angle(qa, qb)))


def same_keypose(a: dict, b: dict) -> bool:
    """Two decisions ask for the same thing: positions within 1 cm, orientations within 5 deg, same gripper."""
    pa, pb = np.asarray(a["pose"]), np.asarray(b["pose"])
    if a["open"] != b["open"] or np.linalg.norm(pa[:3] - pb[:3]) * 1e3 > SAME_MM:
        return False
    return turn_deg(a, b) <= SAME_DEG


def turn_after_grasp(trace: list[dict]) -> float | None:
    """How far the decision after the first closing one turns the gripper, degrees (None without
    one): the experts of PickCube, StackCube and LiftPegUpright lift what they grasped without
    turning it (under 1 degree), so a turn here is the policy re-reading the rotation, not keeping it."""
    closing = next((i for i, k in enumerate(trace) if not k["open"]), None)
    if closing is None or closing + 1 >= len(trace):
        return None
    return turn_deg(trace[closing], trace[closing + 1])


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
    turns = [t for r in records if (t := turn_after_grasp(r.get("keyposes") or [])) is not None]
    return {
        "task": task.removesuffix("-v1"),
        "episodes": len(records),
        "failed": len(failed),
        "decisions (median)": float(np.median([len(r["keyposes"]) for r in failed])) if failed else "-",
        "stuck": len(stuck),
        "stuck from (median)": float(np.median(stuck)) if stuck else "-",
        "a move failed": sum(any(k["status"] != "ok" for k in r["keyposes"]) for r in failed),
        "turn after grasp, deg (median, all episodes)": round(float(np.median(turns)), 1) if turns else "-",
        "task's measures, failed episodes (median)": "; ".join(measures) or "-",
    }


SIM_EVAL_KEY = "eval"
"""The evaluation key of a split ``vihe sim eval`` report's traces (it holds one evaluation)."""


def traces_path(result: Path, key: str, task: str) -> Path:
    """Where a recipe result keeps one evaluation's traces of one task: beside the JSON, gzipped
    (a ten-task evaluation's traces are ~2 MB of JSON, ~10x less compressed)."""
    return result.parent / "traces" / result.stem / f"{key}__{task}.json.gz"


def split_traces(result: Path, key: str, task: str, entry: dict) -> dict:
    """Move the records' ``keyposes`` of ``entry`` into their gzipped file (atomically); returns
    the entry without them, for the result JSON."""
    import gzip

    from vihe.io import atomic_open

    traces = {str(r["seed"]): r["keyposes"] for r in entry["records"] if "keyposes" in r}
    if not traces:
        return entry
    with atomic_open(traces_path(result, key, task), "wb") as handle:
        handle.write(gzip.compress(json.dumps(traces, separators=(",", ":")).encode(), mtime=0))
    records = [{k: v for k, v in r.items() if k != "keyposes"} for r in entry["records"]]
    return {**entry, "records": records}


def attach_traces(result: Path, key: str, evaluation: dict) -> dict:
    """``evaluation`` with each record's ``keyposes`` read back from its traces file, where one exists."""
    import gzip

    tasks = {}
    for task, entry in evaluation.get("tasks", {}).items():
        path = traces_path(result, key, task)
        if path.is_file():
            traces = json.loads(gzip.decompress(path.read_bytes()))
            records = [
                {**r, "keyposes": traces[str(r["seed"])]} if str(r["seed"]) in traces else r for r in entry["records"]
            ]
            entry = {**entry, "records": records}
        tasks[task] = entry
    return {**evaluation, "tasks": tasks}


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


def expert_trace(path: Path) -> list[dict]:
    """A native demonstration's keyframes as decisions (``pose``, ``open``), in the order of its
    ``keyframes``; ``path`` is its ``episode.json``."""
    try:
        episode = json.loads(path.read_text())
        frames = episode["frames"]
        return [
            {"pose": frames["gripper_pose"][k], "open": frames["gripper_open"][k] > 0.5} for k in episode["keyframes"]
        ]
    except (json.JSONDecodeError, KeyError, IndexError, TypeError) as exc:
        raise SystemExit(f"{path}: not a native episode with keyframes ({type(exc).__name__}: {exc})") from None


def demo_turns(root: Path, task: str) -> list[float]:
    """The same turn after the first grasp in the expert demonstrations of ``task`` under
    ``root`` (``benchmarks/recipe.py``'s demos: native episodes with their keyframes)."""
    turns = []
    for path in sorted((root / task / "episodes").glob("*/episode.json")):
        if (t := turn_after_grasp(expert_trace(path))) is not None:
            turns.append(t)
    return turns


def first_departure(trace: list[dict], expert: list[dict]) -> dict:
    """Where a policy's decisions first leave the expert's keyframes: decision k against keyframe k,
    over the shorter of the two. ``decision``: 1-based, or ``"none"``; ``causes``: which of
    ``position`` (> ``DEPART_CM``), ``rotation`` (> ``DEPART_DEG``), ``gripper`` tripped there;
    ``position_cm``/``rotation_deg``: the errors there; without a departure ``ends`` says whether
    the policy stopped short of the expert's keyframes, went on past them, or matched their count."""
    lengths = {"expert_keyframes": len(expert), "policy_decisions": len(trace)}
    for k, (decision, keyframe) in enumerate(zip(trace, expert, strict=False)):
        position_cm = float(np.linalg.norm(np.subtract(decision["pose"][:3], keyframe["pose"][:3]))) * 100
        rotation_deg = turn_deg(decision, keyframe)
        causes = [
            cause
            for cause, tripped in (
                ("position", position_cm > DEPART_CM),
                ("rotation", rotation_deg > DEPART_DEG),
                ("gripper", bool(decision["open"]) != bool(keyframe["open"])),
            )
            if tripped
        ]
        if causes:
            return {
                "decision": k + 1,
                "causes": causes,
                "position_cm": round(position_cm, 2),
                "rotation_deg": round(rotation_deg, 2),
                **lengths,
            }
    if len(trace) < len(expert):
        ends = "policy stopped short"
    elif len(trace) > len(expert):
        ends = "policy went on past the expert's keyframes"
    else:
        ends = "as many decisions as keyframes"
    return {"decision": "none", "causes": [], "position_cm": None, "rotation_deg": None, "ends": ends, **lengths}


def expert_departures(root: Path, task: str, entry: dict) -> dict:
    """The :func:`first_departure` of each failed episode of ``task`` that has an expert
    demonstration of its seed under ``root``, as summary columns and per episode (``departures``)."""
    failed = [r for r in entry["records"] if not r.get("success") and r.get("keyposes")]
    departures, missing = [], 0
    for r in failed:
        path = root / task / "episodes" / f"episode{r['seed']}" / "episode.json"
        if not path.is_file():
            missing += 1
            continue
        departures.append({"seed": r["seed"], **first_departure(r["keyposes"], expert_trace(path))})
    at = [d["decision"] for d in departures if d["decision"] != "none"]
    return {
        "compared with expert": len(departures),
        "no expert demo": missing,
        "first departure (median)": float(np.median(at)) if at else "-",
        **{f"departs on {c}": sum(c in d["causes"] for d in departures) for c in ("position", "rotation", "gripper")},
        "never departs": len(departures) - len(at),
        "departures": departures,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("result", type=Path)
    parser.add_argument("--evaluation", help="recipe results: the evaluation key (default: the latest step)")
    parser.add_argument("--demos", type=Path, help="also the turn after the grasp in these demonstrations")
    parser.add_argument("--expert", type=Path, help="where failed episodes first depart from these demonstrations")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--split", action="store_true", help="move a sim eval report's traces beside it, gzipped")
    args = parser.parse_args()
    if not args.result.is_file():
        raise SystemExit(f"{args.result}: no such file")
    try:
        report = json.loads(args.result.read_text())
    except json.JSONDecodeError as exc:
        raise SystemExit(f"{args.result}: not JSON ({exc})") from None
    if args.expert is not None and not args.expert.is_dir():
        raise SystemExit(f"--expert {args.expert}: no such directory (vihe sim generate --out DIR)")
    key, evaluation = evaluation_of(report, args.evaluation)
    if args.split:
        if key is not None:
            raise SystemExit(f"{args.result}: a recipe result keeps its traces beside it already")
        tasks = {task: split_traces(args.result, SIM_EVAL_KEY, task, e) for task, e in report["tasks"].items()}
        write_json(args.result, {**report, "tasks": tasks})
        return
    # Traces beside the JSON: a recipe's, or a split sim eval report's.
    evaluation = attach_traces(args.result, key or SIM_EVAL_KEY, evaluation)
    if not has_traces(evaluation):
        raise SystemExit(f"{args.result}: its records have no per-decision traces (evaluated before they existed)")
    tasks = evaluation["tasks"]
    rows = [task_summary(task, entry) for task, entry in tasks.items()]
    if args.demos:
        for row, task in zip(rows, tasks, strict=True):
            turns = demo_turns(args.demos, task)
            row["experts' turn after grasp, deg (median)"] = round(float(np.median(turns)), 1) if turns else "-"
    if args.expert:
        for row, (task, entry) in zip(rows, tasks.items(), strict=True):
            row.update(expert_departures(args.expert, task, entry))
    print(markdown_table(rows, [c for c in rows[0] if c != "departures"]))
    if args.json:
        write_json(args.json, {"source": str(args.result), "evaluation": key, "tasks": rows})


if __name__ == "__main__":
    main()
