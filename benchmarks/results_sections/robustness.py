"""Robustness: the shipped VIHE and RVT under each ``vihe sim eval --perturb`` factor and under
``all`` (``experiments/robustness``), read from its result files ``<policy>_<condition>.json``."""

from __future__ import annotations

import json

from benchmarks.common import markdown_table
from benchmarks.results_sections.common import load, result_paths, wilson
from vihe.sim.perturb import FACTORS

CONDITIONS = ("none", *FACTORS, "all")
POLICIES = (("vihe", "VIHE"), ("rvt", "RVT"))
RANDOMISED = "vihe-dr"
"""The study's name for VIHE fine-tuned on demonstrations in randomised scenes (the training-time
fix, ``benchmarks.recipe --perturb all``; its README gives the command)."""


def pooled(report: dict, tasks: list[str]) -> tuple[int, int]:
    """``(successes, episodes)`` of ``report`` over ``tasks`` (every task the same number of seeds)."""
    entries = [report["tasks"][t] for t in tasks]
    return sum(round(e["success"] * e["episodes"]) for e in entries), sum(e["episodes"] for e in entries)


VARIANTS = ("outliers", "denoise")
"""Acting changes the study ran some conditions with (``CONDITION+VARIANT``, its ``VARIANTS``)."""
VARIANT_CONDITIONS = tuple(f"{c}+{v}" for v in VARIANTS for c in CONDITIONS)


def study_reports() -> dict[tuple[str, str], dict]:
    """The study's reports there are, by ``(policy, condition)``."""
    names = (*(p for p, _ in POLICIES), RANDOMISED)
    found = {(p, c): load(f"{p}_{c}.json") for p in names for c in (*CONDITIONS, *VARIANT_CONDITIONS)}
    return {key: r for key, r in found.items() if r is not None}


def _label(condition: str) -> str:
    factor, _, variant = condition.partition("+")
    name = f"`{factor}`" if factor != "none" else "unperturbed"
    return f"{name}, acting with `{variant}`" if variant else name


def _both(reports: dict, condition: str) -> dict | None:
    both = {p: reports.get((p, condition)) for p, _ in POLICIES}
    return None if any(r is None for r in both.values()) else both


def robustness_rows(reports: dict[tuple[str, str], dict], conditions=CONDITIONS) -> list[dict]:
    """Per condition of ``conditions`` VIHE has run (``reports`` by ``(policy, condition)``; RVT's
    cells "not run" where it did not): each
    policy's pooled success with its 95% interval, and its change from its plain unperturbed
    success on the same tasks (negative: a drop), with the fraction it keeps."""
    base = _both(reports, "none")
    if base is None:
        return []
    rows = []
    for condition in conditions:
        ran = {p: reports.get((p, condition)) for p, _ in POLICIES}
        if ran["vihe"] is None:
            continue
        tasks = [
            t
            for t in ran["vihe"]["tasks"]
            if all(t in r["tasks"] for r in (*ran.values(), *base.values()) if r is not None)
        ]
        row = {
            "condition": _label(condition),
            "tasks": _tasks_label(tasks, base["vihe"]),
        }
        rates = {}
        for p, name in POLICIES:
            if ran[p] is None:
                row[f"{name} [95% CI]"] = row[f"{name} change (kept)"] = "not run"
                continue
            k, n = pooled(ran[p], tasks)
            k0, n0 = pooled(base[p], tasks)
            lo, hi = wilson(k, n)
            rates[p] = k / n
            row[f"{name} [95% CI]"] = f"{k / n:.2f} [{lo:.2f}, {hi:.2f}]"
            if condition != "none":
                row[f"{name} change (kept)"] = f"{100 * (k / n - k0 / n0):+.0f} pts ({k / n / max(k0 / n0, 1e-9):.2f})"
            else:
                row[f"{name} change (kept)"] = "-"
        row["VIHE - RVT"] = f"{100 * (rates['vihe'] - rates['rvt']):+.0f} pts" if len(rates) == 2 else "-"
        rows.append(row)
    return rows


def _tasks_label(tasks: list[str], base: dict) -> str:
    """``"all 4"`` when ``tasks`` are every task of the unperturbed ``base``, else their names."""
    return f"all {len(tasks)}" if set(tasks) == set(base["tasks"]) else ", ".join(t.removesuffix("-v1") for t in tasks)


def _rate_cell(report: dict, tasks: list[str]) -> tuple[float, str]:
    k, n = pooled(report, tasks)
    lo, hi = wilson(k, n)
    return k / n, f"{k / n:.2f} [{lo:.2f}, {hi:.2f}]"


def randomised_rows(reports: dict[tuple[str, str], dict]) -> list[dict]:
    """Per condition the randomised VIHE ran: the shipped VIHE (plain, and acting with ``denoise``
    where it ran so), the randomised one (which trains and acts with the denoised cloud), the
    difference, and the randomised one's change from its own unperturbed run on the same tasks."""
    base = reports.get((RANDOMISED, "none"))
    shipped_base = reports.get(("vihe", "none"))
    if base is None or shipped_base is None:
        return []
    rows = []
    for condition in CONDITIONS:
        fixed, shipped = reports.get((RANDOMISED, condition)), reports.get(("vihe", condition))
        if fixed is None or shipped is None:
            continue
        tasks = [t for t in fixed["tasks"] if all(t in r["tasks"] for r in (shipped, base, shipped_base))]
        if not tasks:
            continue
        denoised = reports.get(("vihe", f"{condition}+denoise"))
        if denoised is not None and not all(t in denoised["tasks"] for t in tasks):
            denoised = None  # not run on the same tasks: no cell to set beside
        shipped_rate, shipped_cell = _rate_cell(shipped, tasks)
        rate, cell = _rate_cell(fixed, tasks)
        own_base, _ = _rate_cell(base, tasks)
        rows.append(
            {
                "condition": _label(condition),
                "tasks": _tasks_label(tasks, shipped_base),
                "shipped VIHE": shipped_cell,
                "shipped, acting with `denoise`": _rate_cell(denoised, tasks)[1] if denoised else "not run",
                "randomised VIHE": cell,
                "randomised - shipped": f"{100 * (rate - shipped_rate):+.0f} pts",
                "randomised change (kept)": "-"
                if condition == "none"
                else f"{100 * (rate - own_base):+.0f} pts ({rate / max(own_base, 1e-9):.2f})",
            }
        )
    return rows


def per_task_rows(reports: dict[tuple[str, str], dict]) -> list[dict]:
    """Per task, each condition's successes ``VIHE / RVT`` (of the seeds run; ``-`` for RVT where it
    did not run the condition)."""
    rows: dict[str, dict] = {}
    for condition in CONDITIONS:
        ran = {p: reports.get((p, condition)) for p, _ in POLICIES}
        if ran["vihe"] is None:
            continue
        for task in ran["vihe"]["tasks"]:
            row = rows.setdefault(task, {"task": task.removesuffix("-v1")})
            row[condition] = " / ".join(
                str(pooled(r, [task])[0]) if r is not None and task in r["tasks"] else "-" for r in ran.values()
            )
    columns = ["task", *(c for c in CONDITIONS if any(c in r for r in rows.values()))]
    return [{c: r.get(c, "-") for c in columns} for r in rows.values()]


def failure_lines() -> list[str]:
    """A line per failure picture (``failure_sheets.py``'s records): what it shows and where."""
    lines = []
    for path in result_paths("failure_sheet_*.json"):
        f = json.loads(path.read_text())
        name = "VIHE" if f["policy"] == "vihe" else "RVT"
        lines.append(
            f"Why {name} fails under `{f['condition']}`: [docs/{f['picture']}]({f['picture']}), {f['task']} seed "
            f"{f['seed']}, every stage of decision {f['decision']} unperturbed (above) and perturbed (below), "
            "the first decision that departs (> 2 cm, > 10° or the gripper)"
            + (f": {f['distance_cm']:.1f} cm and {f['turn_deg']:.0f}° apart." if "turn_deg" in f else ".")
        )
    return [*lines, ""] if lines else []


def robustness_section() -> list[str]:
    reports = study_reports()
    rows = robustness_rows(reports)
    if not rows:
        return []
    base = reports[("vihe", "none")]
    variant_rows = robustness_rows(reports, VARIANT_CONDITIONS)
    per_task = per_task_rows(reports)
    episodes = sorted({e["episodes"] for r in reports.values() for e in r["tasks"].values()})
    seeds = " or ".join(map(str, episodes))
    return [
        "## Robustness: the shipped pair under COLOSSEUM's perturbations (`experiments/robustness`)",
        "",
        (
            f"`vihe sim eval --perturb FACTOR`, {len(base['tasks'])} tasks chosen before any perturbed run "
            f"({', '.join(t.removesuffix('-v1') for t in base['tasks'])}: both shipped policies solve them), "
            f"{seeds} seeds from {base['seed']} each, at most {base['max_keyframe_steps']} keyposes; success "
            "pooled over the tasks that take the factor; change: against the same tasks unperturbed (same seeds, "
            "same scenes), kept: perturbed / unperturbed. "
            "Factors as in `docs/simulation.md`; `all` is every factor each task can take at once."
        ),
        "",
        markdown_table(rows, list(rows[0])),
        "",
        *(
            [
                (
                    "Acting with a denoised cloud, the weights unchanged: `outliers` (`--set data.outlier_voxel=0.01 "
                    "--set data.outlier_min_points=8`: the cloud's isolated points dropped before rendering) and "
                    "`denoise` (`--set data.depth_median=5` too: each depth image median-filtered over 5 x 5 pixels "
                    "first); change and kept against the plain unperturbed run:"
                ),
                "",
                markdown_table(variant_rows, list(variant_rows[0])),
                "",
            ]
            if variant_rows
            else []
        ),
        *(
            [
                (
                    "The training-time fix, `vihe-dr`: VIHE trained on demonstrations in randomised scenes as "
                    "well as plain ones (`benchmarks.recipe --perturb`; its command and settings in "
                    "`experiments/robustness/README.md`), on the same seeds and tasks as the shipped VIHE:"
                ),
                "",
                markdown_table(fixed_rows, list(fixed_rows[0])),
                "",
            ]
            if (fixed_rows := randomised_rows(reports))
            else []
        ),
        *failure_lines(),
        f"Successes per task (of {seeds}), VIHE / RVT:",
        "",
        markdown_table(per_task, list(per_task[0])),
        "",
    ]
