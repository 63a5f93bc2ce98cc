"""Diagnostics: how the policies fail (per-decision traces), how precise a keyframe must be,
whether the relative stages read their rig's turn, and the decision latency."""

from __future__ import annotations

import json

from benchmarks.common import markdown_table
from benchmarks.episode_traces import evaluation_of
from benchmarks.results_sections.common import load, rate, result_path, result_paths


def traces_section(recipes: dict) -> list[str]:
    """How each recipe's final evaluation failed, from its per-decision traces (evaluations made
    before the traces existed are skipped)."""
    from benchmarks.episode_traces import SAME_DEG, SAME_MM, attach_traces, has_traces, task_summary

    lines = []
    for config, r in recipes.items():
        if not any(k.startswith("step_") and "+" not in k for k in r.get("evaluations", {})):
            continue
        key, evaluation = evaluation_of(r)
        stored = load(f"episode_traces_{config}.json")  # written with --demos: the experts' turn beside the policy's
        if stored and stored.get("evaluation") == key:
            rows = sorted(stored["tasks"], key=lambda row: row["task"])
        else:
            evaluation = attach_traces(result_path(f"recipe_{config}.json"), key, evaluation)
            if not has_traces(evaluation):
                continue
            rows = [task_summary(task, entry) for task, entry in sorted(evaluation["tasks"].items())]
        lines += [f"`{config}` at {key.replace('_', ' ')}:", "", markdown_table(rows, list(rows[0])), ""]
    for path in result_paths("grasp_turn_*.json"):  # `vihe sim eval --json` of a shipped policy
        report = json.loads(path.read_text())
        rows = [task_summary(task, entry) for task, entry in sorted(report["tasks"].items())]
        lines += [
            (
                f"`{report['policy']}` (`vihe sim eval`, seeds {report['seed']}.., at most "
                f"{report['max_keyframe_steps']} keyposes; `{path.name}`):"
            ),
            "",
            markdown_table(rows, list(rows[0])),
            "",
        ]
    if not lines:
        return []
    return [
        "## How the policies fail (per-decision traces)",
        "",
        (
            "`benchmarks/episode_traces.py` over the records' `keyposes`: per task, its failed episodes; "
            f"*stuck*: the last three decisions ask for the same keypose (within {SAME_MM:.0f} mm and "
            f"{SAME_DEG:.0f} deg, same gripper state), from the decision given; the task's own measures "
            "(`env.evaluate()` after every move) as flags ever true and distances or angles at the end (best); "
            "*turn after grasp*: how far the decision after the first closing one turns the gripper "
            "(`--demos`: the same in the expert demonstrations the policy was trained on)."
        ),
        "",
        *lines,
    ]


def oracle_precision_section() -> list[str]:
    """``experiments/insertion_precision/oracle_precision.py``:
    the oracle with its keyposes rounded to action classes."""
    r = load("oracle_precision.json")
    if r is None:
        return []
    rows = []
    for name, row in r["rows"].items():
        entry = {
            "keyposes": name,
            "rotation classes": f"{row['rotation_class_deg']:g} deg" if row["rotation_class_deg"] else "exact",
            "position grid": f"{row['position_cell_m'] * 1e3:.1f} mm" if row["position_cell_m"] else "exact",
        }
        entry.update({t.removesuffix("-v1"): rate(e) for t, e in row["tasks"].items()})
        rows.append(entry)
    return [
        "## How precise must a keyframe be? The oracle, rounded",
        "",
        (
            "`experiments/insertion_precision/oracle_precision.py`: the oracle's keyposes rounded as a policy's "
            "action classes "
            "round them (rotations to world-frame Euler classes, positions to a world-aligned grid); "
            "counted on the seeds the expert solved."
        ),
        "",
        markdown_table(rows, list(rows[0])),
        "",
    ]


def rig_turn_section() -> list[str]:
    """``experiments/rotation_refinement/rig_turn_probe.py``: do the relative heads read their rig's turn, and is the
    turn in what they read (``rig_turn_readout.json``)?"""
    r = load("rig_turn_readout.json")
    if r is None:
        return []
    rows = []
    for name, run in r["runs"].items():
        probe = run["probe"]
        loss = run.get("rotation_loss_last_200_steps")
        rows.append(
            {
                "policy": f"`{name}`: {run['what']}" + (f", {run['steps']} steps" if run.get("steps") else ""),
                "gain (stage 1 / 2)": " / ".join(f"{probe[s]['gain']:.2f}" for s in sorted(probe)),
                "readout r": " / ".join(f"{probe[s]['readout']['correlation']:.2f}" for s in sorted(probe)),
                "readout MAE (constant answer)": " / ".join(
                    f"{probe[s]['readout']['mae']:.1f}° ({probe[s]['readout']['mae_constant']:.1f}°)"
                    for s in sorted(probe)
                ),
                "rotation loss, last 200 steps (stage 1 / 2)": (
                    " / ".join(f"{loss[s]:.2f}" for s in ("1", "2")) if loss else "-"
                ),
            }
        )
    return [
        "## Do the relative stages read their rig's turn? (`experiments/rotation_refinement/rig_turn_probe.py`)",
        "",
        (
            f"Data: {r['data']}; probe: `{r['probe']}`. Gain: the least-squares slope of a stage's answered"
            " relative yaw against the one its rig's turn calls for (1: read in full, 0: ignored). Readout: a"
            " ridge regression from the head's own inputs to the turn, scored on held-out samples. The"
            " perturbation prior's entropy is 2.52 nats."
        ),
        "",
        markdown_table(rows, list(rows[0])),
        "",
    ]


def latency_section() -> list[str]:
    r = load("inference.json")
    if r is None:
        return [
            "## Decision latency",
            "",
            "Not run yet: `benchmarks/inference.py --json benchmarks/results/inference.json`.",
            "",
        ]
    rows = r.get("rows", [])
    lines = ["## Decision latency", "", markdown_table(rows, list(rows[0])) if rows else "no rows", ""]
    ensemble = load("inference_ensemble.json")
    if ensemble and ensemble.get("rows"):
        keys = ["device", "config", "stages", "image_px", "total_ms", "render_ms", "network_ms", "head_ms"]
        rows = [
            {**{k: row[k] for k in keys}, "with the ensemble, ms": row.get("ensemble_ms") or "-"}
            for row in ensemble["rows"]
        ]
        yaws = ensemble["rows"][-1].get("ensemble_yaws_deg")
        lines += [
            (
                "The 40-demonstration pair, and a decision with the test-time ensemble "
                f"(`action.test_time_yaws_deg={yaws}`) at full depth (`benchmarks/results/inference_ensemble.json`):"
            ),
            "",
            markdown_table(rows, list(rows[0])),
            "",
        ]
    return lines
