"""Ablations: acting changes of the same weights, and the retrained rows of
``experiments/ablations/ablations.py`` against the paper's Table 2."""

from __future__ import annotations

from benchmarks.common import markdown_table
from benchmarks.results_sections.common import load, rate, training_minutes, wilson


def ablation_section(recipes: dict) -> list[str]:
    """Acting ablations of the same weights (``recipe.py --act-set ...``, keys ``step_N+k=v``)
    beside the unablated evaluation of that step, on the tasks both ran."""
    lines = ["## Ablations", ""]
    rows = []
    for config, r in recipes.items():
        evals = r.get("evaluations", {})
        for key, e in evals.items():
            base_key, _, change = key.partition("+")
            base = evals.get(base_key, {}).get("tasks", {})
            tasks = [t for t in e.get("tasks", {}) if t in base]
            if not change or not tasks:
                continue
            row = {
                "policy": config,
                "weights": base_key.replace("_", " "),
                "change (acting only)": change.replace("+", ", "),
            }
            for t in tasks:
                row[t.removesuffix("-v1")] = f"{e['tasks'][t]['success']:.2f} (full {base[t]['success']:.2f})"
            row["mean"] = (
                f"{sum(e['tasks'][t]['success'] for t in tasks) / len(tasks):.2f} "
                f"(full {sum(base[t]['success'] for t in tasks) / len(tasks):.2f})"
            )
            rows.append(row)
    if rows:
        columns = [k for k in dict.fromkeys(k for row in rows for k in row) if k != "mean"] + ["mean"]
        lines += [
            "Same weights, one acting change each, on the same seeds; the unablated rate in brackets.",
            "",
            markdown_table([{c: row.get(c, "-") for c in columns} for row in rows], columns),
            "",
        ]
    return lines + retrained_ablation_lines()


def _retrained_rows(table: dict) -> tuple[list[dict], list[str], dict]:
    """Per ``experiments/ablations/ablations.py`` row of ``table`` (name -> switches): its table row, or its
    name among the missing; and its final evaluation by name."""
    from experiments.ablations.ablations import TASKS

    rows, missing, finals_by_row = [], [], {}
    for name, switches in table.items():
        r = load(f"ablation_{name}.json")
        evals = (r or {}).get("evaluations", {})
        finals = [(int(k.split("_")[1]), e) for k, e in evals.items() if k.startswith("step_") and "+" not in k]
        if not finals:
            missing.append(name)
            continue
        step, e = max(finals, key=lambda x: x[0])
        finals_by_row[name] = e
        row = {"row": name, "switches": " ".join(switches) or "(full model)"}
        for t in TASKS:
            row[t.removesuffix("-v1")] = rate(e["tasks"][t]) if t in e.get("tasks", {}) else "not run"
        done = e.get("tasks", {})
        row["mean"] = f"{sum(x['success'] for x in done.values()) / max(1, len(done)):.2f}"
        row["steps / min"] = f"{step} / {training_minutes(r):.0f}"
        rows.append(row)
    return rows, missing, finals_by_row


def retrained_ablation_lines() -> list[str]:
    """``experiments/ablations/ablations.py`` rows: each switch retrained on the 4-task subset at one budget;
    then its candidate rows (changes beyond the paper) that have run."""
    from experiments.ablations.ablations import CANDIDATES, ROWS

    rows, missing, finals_by_row = _retrained_rows(ROWS)
    lines = ["### Retrained ablations (4-task subset, equal budget)", ""]
    if rows:
        lines += [
            (
                "`experiments/ablations/ablations.py`: each row the recipe's settings with one switch, trained on 20 "
                "demonstrations of each task for the same minutes, evaluated on the recipe's seeds."
            ),
            "",
            markdown_table(rows, list(rows[0])),
            "",
        ]
        lines += [ablation_ordering(finals_by_row), ""]
    if missing:
        lines += [f"Not run yet: {', '.join(missing)} (`experiments/ablations/ablations.py --only ...`).", ""]
    extra, _, _ = _retrained_rows({"full": ROWS["full"], **CANDIDATES})
    if len(extra) > 1:
        lines += [
            (
                "Other switches on the same protocol (`experiments/ablations/ablations.py --only NAME`; changes beyond "
                "the paper, and `gripper_rig_frame`, the earlier in-hand rig frame), against the full row:"
            ),
            "",
            markdown_table(extra, list(extra[0])),
            "",
        ]
    return lines


def ablation_ordering(finals: dict) -> str:
    """The rows ordered by mean success, and which fall below the full model beyond the seeds'
    noise (on some task the row's 95% interval lies wholly under the full model's), set against
    the paper's Table 2, where the full model leads each ablation."""

    def interval(entry):
        n = entry["episodes"]
        return wilson(round(entry["success"] * n), n)

    def mean(e):
        return sum(t["success"] for t in e["tasks"].values()) / max(1, len(e["tasks"]))

    order = sorted(finals, key=lambda n: -mean(finals[n]))
    text = "Ordering by mean success: " + ", ".join(f"{n} {mean(finals[n]):.2f}" for n in order) + "."
    full = finals.get("full")
    if full is None:
        return text
    below = [
        n
        for n, e in finals.items()
        if n != "full"
        and any(t in full["tasks"] and interval(v)[1] < interval(full["tasks"][t])[0] for t, v in e["tasks"].items())
    ]
    others = [n for n in finals if n not in below and n != "full"]
    text += (
        " In the paper's Table 2 the full model leads each ablation; here "
        + (
            f"{', '.join(below)} {'falls' if len(below) == 1 else 'fall'} below the full model beyond the noise"
            if below
            else "no row falls below the full model beyond the noise"
        )
        + (f", and {', '.join(others)} {'does' if len(others) == 1 else 'do'} not" if others else "")
        + " (a row counts as below where, on some task, its 95% interval lies wholly under the full model's)."
    )
    return text
