"""Language: the shipped pair on the colour tasks, where only the instruction says which cube
(``experiments/language_grounding``), read from its files ``language_<policy>_<condition>.json``:
per task and condition, per variation (colour) with 95% intervals, and the counterparts."""

from __future__ import annotations

from benchmarks.common import markdown_table
from benchmarks.results_sections.common import load, wilson

CONDITIONS = ("own", "shuffled", "paraphrase")
POLICIES = (("vihe", "VIHE"), ("rvt", "RVT"))
COUNTERPARTS = {
    "PickColorCube-v1": "PickCube-v1",
    "PushColorCube-v1": "PushCube-v1",
    "StackColorCube-v1": "StackCube-v1",
}


def _rate(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return f"{k / n:.2f} [{lo:.2f}, {hi:.2f}] ({k}/{n})" if n else "-"


def by_variation(report: dict, task: str) -> dict[int, tuple[int, int]]:
    """``{variation: (successes, episodes)}`` of ``task`` in ``report`` (a record's ``variation``)."""
    out: dict[int, tuple[int, int]] = {}
    for r in report["tasks"][task]["records"]:
        if "variation" not in r:  # the simulator failed before the episode began
            continue
        k, n = out.get(r["variation"], (0, 0))
        out[r["variation"]] = (k + bool(r["success"]), n + 1)
    return dict(sorted(out.items()))


def _instruction(report: dict, task: str, variation: int) -> str:
    """The instruction the ``own`` report gave ``variation``'s episodes (its colour, in words)."""
    return next(r["instruction"] for r in report["tasks"][task]["records"] if r.get("variation") == variation)


def language_rows(reports: dict[tuple[str, str], dict]) -> tuple[list[dict], list[dict]]:
    """``reports`` by ``(policy, condition)`` (condition of :data:`CONDITIONS` or ``counterpart``):
    the summary rows (per task: each policy's success per condition, and its counterpart's) and the
    per-variation rows (per task and variation, each policy's ``own`` success)."""
    summary, per_variation = [], []
    own = {p: reports.get((p, "own")) for p, _ in POLICIES}
    if any(r is None for r in own.values()):
        return [], []
    for task in own["vihe"]["tasks"]:
        row = {"task": task.removesuffix("-v1"), "variations": len(by_variation(own["vihe"], task))}
        for p, name in POLICIES:
            for condition in CONDITIONS:
                r = reports.get((p, condition))
                if r is not None and task in r["tasks"]:
                    e = r["tasks"][task]
                    row[f"{name} {condition}"] = _rate(round(e["success"] * e["episodes"]), e["episodes"])
            c = reports.get((p, "counterpart"))
            if c is not None and COUNTERPARTS[task] in c["tasks"]:
                e = c["tasks"][COUNTERPARTS[task]]
                row[f"{name} {COUNTERPARTS[task].removesuffix('-v1')}"] = f"{e['success']:.2f}"
        summary.append(row)
        variations = {p: by_variation(own[p], task) for p, _ in POLICIES}
        for v, (k, n) in variations["vihe"].items():
            row = {"task": task.removesuffix("-v1"), "variation": v, "instruction": _instruction(own["vihe"], task, v)}
            row["VIHE [95% CI]"] = _rate(k, n)
            row["RVT [95% CI]"] = _rate(*variations["rvt"].get(v, (0, 0)))
            per_variation.append(row)
    return summary, per_variation


def language_section() -> list[str]:
    reports = {(p, c): load(f"language_{p}_{c}.json") for p, _ in POLICIES for c in (*CONDITIONS, "counterpart")}
    reports = {k: r for k, r in reports.items() if r is not None}
    summary, per_variation = language_rows(reports)
    if not summary:
        return []
    seed = reports[("vihe", "own")]["seed"]
    columns = list(dict.fromkeys(k for row in summary for k in row))
    return [
        "## Language: the colour tasks (`experiments/language_grounding`)",
        "",
        (
            f"`vihe sim eval --instructions own|shuffled|paraphrase`, 25 seeds from {seed} per task (the variation "
            "is the seed modulo the number of variations). `own`: each episode its variation's instruction; "
            "`shuffled`: another variation's (a policy that follows the words moves the cube they name, the wrong one, "
            "and fails; one that ignores them scores about 1 / variations whatever it is told); "
            "`paraphrase`: a wording never seen in training. Beside: the single-object task each colour task is "
            "made from, on the same seeds."
        ),
        "",
        markdown_table(summary, columns),
        "",
        "Per variation (`own`):",
        "",
        markdown_table(per_variation, list(per_variation[0])),
        "",
    ]
