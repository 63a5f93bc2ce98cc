"""Language: policies on the colour tasks, where only the instruction says which cube
(``experiments/language_grounding``), read from its files ``language_<policy>_<condition>.json``:
per task and condition, per variation (colour) with 95% intervals, and the counterparts. The
shipped pair first, then any other policy the study ran (``--policy NAME=SOURCE``)."""

from __future__ import annotations

from benchmarks.common import markdown_table
from benchmarks.results_sections.common import load, result_paths, wilson

CONDITIONS = ("own", "shuffled", "paraphrase")
POLICIES = (("vihe", "VIHE"), ("rvt", "RVT"))
"""The shipped pair's study names and how the tables call them; another policy goes by its name."""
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
    per-variation rows (per task and variation, each policy's ``own`` success). Policies with an
    ``own`` report appear, the shipped ones first."""
    names = dict(POLICIES)
    policies = [p for p in dict.fromkeys([*names, *(p for p, _ in reports)]) if reports.get((p, "own"))]
    if not policies:
        return [], []
    summary, per_variation = [], []
    own = {p: reports[(p, "own")] for p in policies}
    first = own[policies[0]]
    for task in first["tasks"]:
        row = {"task": task.removesuffix("-v1"), "variations": len(by_variation(first, task))}
        for p in policies:
            name = names.get(p, p)
            for condition in CONDITIONS:
                r = reports.get((p, condition))
                if r is not None and task in r["tasks"]:
                    e = r["tasks"][task]
                    row[f"{name} {condition}"] = _rate(round(e["success"] * e["episodes"]), e["episodes"])
            c = reports.get((p, "counterpart"))
            if c is not None and COUNTERPARTS[task] in c["tasks"]:
                e = c["tasks"][COUNTERPARTS[task]]
                # one column for every task's counterpart (each row names its own)
                row[f"{name} counterpart"] = f"{e['success']:.2f} ({COUNTERPARTS[task].removesuffix('-v1')})"
        summary.append(row)
        variations = {p: by_variation(own[p], task) if task in own[p]["tasks"] else {} for p in policies}
        for v in variations[policies[0]]:
            row = {"task": task.removesuffix("-v1"), "variation": v, "instruction": _instruction(first, task, v)}
            for p in policies:
                row[f"{names.get(p, p)} [95% CI]"] = _rate(*variations[p].get(v, (0, 0)))
            per_variation.append(row)
    return summary, per_variation


def studied_policies() -> list[str]:
    """Every policy with an ``own`` report, by its study name."""
    found = [p.name.removeprefix("language_").removesuffix("_own.json") for p in result_paths("language_*_own.json")]
    return list(dict.fromkeys([*(p for p, _ in POLICIES), *sorted(found)]))


def language_section() -> list[str]:
    reports = {(p, c): load(f"language_{p}_{c}.json") for p in studied_policies() for c in (*CONDITIONS, "counterpart")}
    reports = {k: r for k, r in reports.items() if r is not None}
    summary, per_variation = language_rows(reports)
    if not summary:
        return []
    seed = next(r["seed"] for (p, c), r in reports.items() if c == "own")
    columns = list(dict.fromkeys(k for row in summary for k in row))
    return [
        "## Language: the colour tasks (`experiments/language_grounding`)",
        "",
        (
            f"`vihe sim eval --instructions own|shuffled|paraphrase`, 25 seeds from {seed} per task (the seed decides "
            "the variation; four consecutive seeds share a scene and name four different cubes to move). "
            "`own`: each episode its variation's instruction; "
            "`shuffled`: another variation's (a policy that follows the words moves the cube they name, the wrong one, "
            "and fails; one that ignores them scores about 1 / variations whatever it is told); "
            "`paraphrase`: a wording never seen in training. Beside: the single-object task each colour task is "
            "made from, on the same seeds."
            + (
                f" {', '.join(f'`{p}`' for p in others)}: not shipped; what each is and how it was trained is in "
                "`experiments/language_grounding/README.md`."
                if (others := sorted({p for p, _ in reports} - {p for p, _ in POLICIES}))
                else ""
            )
        ),
        "",
        markdown_table(summary, columns),
        "",
        "Per variation (`own`):",
        "",
        markdown_table(per_variation, list(per_variation[0])),
        "",
    ]
