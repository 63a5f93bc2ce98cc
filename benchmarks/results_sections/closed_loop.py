"""Closed-loop sections: the ManiSkill suite's expert and oracle, the trained and the shipped
policies per task, and VIHE's lead over the RVT baseline."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.common import markdown_table
from benchmarks.episode_traces import evaluation_of
from benchmarks.results_sections.common import (
    REPO,
    RESULTS,
    expert_evaluation,
    load,
    provenance_evaluation,
    rate,
    result_paths,
    training_minutes,
)


def demonstrations(protocol: dict) -> str:
    """What a recipe trained on, e.g. "40 demonstrations" or "40 + 40 randomised (`all`) demonstrations",
    and the weights it started from when it fine-tuned."""
    text = f"{protocol['demos']}"
    if "perturb" in protocol:
        text += f" + {protocol['perturbed_demos']} randomised (`--perturb {protocol['perturb']}`)"
    text += " demonstrations"
    start = next((o.split("=", 1)[1] for o in protocol.get("set", []) if o.startswith("training.init_from=")), None)
    return text + (f" (fine-tuned from `{start}`)" if start else "")


def suite_section() -> list[str]:
    sim = load("sim.json")
    if sim is None:
        return ["## The ManiSkill suite", "", "Not run yet: `benchmarks/sim.py --episodes 25`.", ""]
    rows = [
        {
            "task": r["task"].removesuffix("-v1"),
            "expert success (of seeds)": f"{r['expert_success']:.2f} ({r['seeds']})",
            "oracle success [95% CI]": rate({"success": r["oracle_success"], "episodes": r["oracle_episodes"]}),
            "oracle failure causes": r.get("failure_causes", "-"),
            "s / episode": r["oracle_s_per_episode"],
        }
        for r in sim["rows"]
    ]
    return [
        "## The ManiSkill suite: expert and oracle",
        "",
        (
            f"`benchmarks/sim.py --episodes {sim['rows'][0]['seeds']}`, seeds {sim['seed']}.. (oracle: the expert's "
            f"keyframes of the same seed replayed through the executor, held objects as `{sim['oracle_frame']}` poses; "
            "counted on the seeds the expert solved). 95% intervals are Wilson score intervals."
        ),
        "",
        markdown_table(rows, list(rows[0])),
        "",
    ]


def policy_section() -> tuple[list[str], dict]:
    recipes = {}
    for path in result_paths("recipe_*.json"):
        recipes[path.stem.removeprefix("recipe_")] = json.loads(path.read_text())
    if not recipes:
        return ["## Trained policies", "", "Not run yet: `benchmarks/recipe.py`.", ""], recipes
    lines = ["## Trained policies, closed loop", ""]
    finals = {}
    for config, r in recipes.items():
        evals = r.get("evaluations", {})
        if not evals:
            continue
        if not any(k.startswith("step_") and "+" not in k for k in evals):
            continue
        step, _ = evaluation_of(r)  # the latest plain step
        finals[config] = (step, evals[step])
        p = r["protocol"]
        minutes = training_minutes(r)
        lines.append(
            f"- `{config}`{' (' + ', '.join(f'`{c}`' for c in p['set']) + ')' if p.get('set') else ''}: "
            f"{demonstrations(p)} per task, {step.replace('_', ' ')} of {p['steps']}, "
            f"{minutes:.0f} min of training on this CPU; {evals[step]['episodes']} episodes per task from seed "
            f"{evals[step]['eval_seed']}."
        )
    if not finals:
        for config, r in recipes.items():
            trained = r.get("training", [])
            done = trained[-1]["steps"] if trained else 0
            minutes = training_minutes(r)
            lines.append(
                f"- `{config}`: trained to step {done} of {r['protocol']['steps']} ({minutes:.0f} min so far); "
                "no checkpoint evaluated yet."
            )
        return [*lines, ""], recipes
    oracle = expert_evaluation(recipes.values())
    rows = success_rows({config: e for config, (_, e) in finals.items()})
    for row in rows[:-1]:
        expert = oracle.get("tasks", {}).get(row["task"] + "-v1")
        row["expert, same seeds"] = f"{expert['expert_success']:.2f} ({expert['seeds']})" if expert else "not run"
    experts = [e["expert_success"] for e in oracle.get("tasks", {}).values()]
    rows[-1]["expert, same seeds"] = f"{sum(experts) / len(experts):.2f}" if experts else "not run"
    lines += ["", markdown_table(rows, list(rows[0])), "", *comparison_lines(finals, recipes)]
    lines += acting_change_lines(recipes)
    return lines, recipes


def success_rows(evaluations: dict[str, dict]) -> list[dict]:
    """Per-task success (with its interval) of each named evaluation, one row per task of any of
    them, then their means over the tasks each ran."""
    tasks = sorted({t for e in evaluations.values() for t in e.get("tasks", {})})
    rows = [
        {
            "task": task.removesuffix("-v1"),
            **{n: rate(e["tasks"][task]) if task in e.get("tasks", {}) else "not run" for n, e in evaluations.items()},
        }
        for task in tasks
    ]
    mean = {"task": "mean"}
    for name, e in evaluations.items():
        done = e.get("tasks", {})
        mean[name] = f"{sum(t['success'] for t in done.values()) / max(1, len(done)):.2f} ({len(done)} tasks)"
    return [*rows, mean]


def acting_change_lines(recipes: dict, min_recipes: int = 2) -> list[str]:
    """One table per acting change (``recipe.py --act-set``) that at least ``min_recipes`` recipes
    were evaluated with: each recipe's latest step evaluated with it. Recipes evaluated only with
    a change (no plain row above) are in these tables alone."""
    latest: dict[str, dict[str, tuple[int, dict]]] = {}
    for config, r in recipes.items():
        for key, evaluation in r.get("evaluations", {}).items():
            step, plus, change = key.partition("+")
            if not (plus and step.startswith("step_") and evaluation.get("tasks")):
                continue
            n = int(step.split("_")[1])
            if n >= latest.setdefault(change, {}).get(config, (-1, None))[0]:
                latest[change][config] = (n, evaluation)
    lines = []
    for change, runs in sorted(latest.items()):
        if len(runs) < min_recipes:
            continue
        rows = success_rows({config: e for config, (_, e) in runs.items()})
        steps = ", ".join(f"`{config}` step {n}" for config, (n, _) in runs.items())
        lines += [f"Acting with `{change}` ({steps}; the same seeds):", "", markdown_table(rows, list(rows[0])), ""]
    return lines


def shipped_section(root: Path | None = None) -> list[str]:
    """Per-task success of the shipped ``pretrained`` and ``pretrained:rvt`` as they act (their
    shipped configs include the acting changes they were evaluated with): the evaluation each
    policy's ``provenance.json`` names, read from its recipe's JSON."""
    root = root or REPO / "src" / "vihe" / "pretrained"
    columns, evaluations, notes = [], {}, []
    for name, label in (("vihe", "`pretrained` (VIHE)"), ("rvt", "`pretrained:rvt` (RVT baseline)")):
        path = root / name / "provenance.json"
        if not path.is_file():
            continue
        prov = json.loads(path.read_text())
        json_path, key, recipe, evaluation = provenance_evaluation(prov)
        if evaluation is None:
            notes.append(f"{label}: `{key}` not in `{json_path}`.")
            continue
        columns.append(label)
        evaluations[label] = evaluation
        acting = ", ".join(f"`{o}`" for o in prov.get("acting", [])) or "the preset's"
        notes.append(
            f"{label}: `{json_path}`, step {prov['checkpoint_step']} of {prov['protocol']['steps']}, "
            f"{demonstrations(prov['protocol'])} per task, {training_minutes(recipe):.0f} min of training; "
            f"acting {acting}; {evaluation['episodes']} episodes per task from seed {evaluation['eval_seed']}."
        )
    if not columns:
        return []
    tasks = list(dict.fromkeys(t for e in evaluations.values() for t in e.get("tasks", {})))
    rows = []
    for t in tasks:
        row = {"task": t.removesuffix("-v1")}
        for c in columns:
            row[c] = rate(evaluations[c]["tasks"][t]) if t in evaluations[c]["tasks"] else "not run"
        rows.append(row)
    rows.append({"task": "mean"})
    for c in columns:
        done = evaluations[c]["tasks"].values()
        rows[-1][c] = f"{sum(e['success'] for e in done) / len(done):.2f}"
    oracle = expert_evaluation(json.loads(f.read_text()) for f in result_paths("recipe_*.json"))
    if oracle:
        expert = oracle.get("tasks", {})
        for row, t in zip(rows, [*tasks, None], strict=True):
            if t is None:
                row["expert, same seeds"] = f"{sum(e['expert_success'] for e in expert.values()) / len(expert):.2f}"
            else:
                row["expert, same seeds"] = f"{expert[t]['expert_success']:.2f}" if t in expert else "not run"
    return [
        "## The shipped policies, as they act",
        "",
        *[f"- {n}" for n in notes],
        "",
        markdown_table(rows, list(rows[0])),
        "",
    ]


SHIPPED_REEVALUATIONS = (("vihe", "pretrained", "VIHE"), ("rvt", "pretrained:rvt", "RVT"))


def reevaluation_section(root: Path | None = None, results: Path | None = None) -> list[str]:
    """The shipped pair re-evaluated with the current executor (``vihe sim eval --policy
    pretrained[:rvt] ... --json benchmarks/results/shipped_eval_<name>.json``) beside the
    evaluation their ``provenance.json`` names (the executor they were shipped with)."""
    root, results = root or REPO / "src" / "vihe" / "pretrained", results or RESULTS
    columns, notes = {}, []
    for name, policy, label in SHIPPED_REEVALUATIONS:
        report_path, prov_path = results / f"shipped_eval_{name}.json", root / name / "provenance.json"
        if not (report_path.is_file() and prov_path.is_file()):
            continue
        report = json.loads(report_path.read_text())
        episodes = max(e["episodes"] for e in report["tasks"].values())
        notes.append(
            f"- {label}: `vihe sim eval --policy {policy} --tasks {','.join(report['tasks'])} --episodes {episodes} "
            f"--seed {report['seed']} --max-keyframe-steps {report['max_keyframe_steps']} --json "
            f"benchmarks/results/shipped_eval_{name}.json`"
        )
        shipped = provenance_evaluation(json.loads(prov_path.read_text()))[3]
        if shipped is not None:
            columns[f"{label}, as shipped"] = shipped["tasks"]
        columns[f"{label}, current executor"] = report["tasks"]
    if not columns:
        return []
    tasks = list(dict.fromkeys(t for c in columns.values() for t in c))
    table = [
        {"task": t.removesuffix("-v1"), **{k: rate(c[t]) if t in c else "not run" for k, c in columns.items()}}
        for t in tasks
    ]
    table.append(
        {"task": "mean", **{k: f"{sum(e['success'] for e in c.values()) / len(c):.2f}" for k, c in columns.items()}}
    )
    return [
        "## The shipped policies with the current executor",
        "",
        "The seeds of their recorded evaluation, run again after the executor changed (with the fingers shut on",
        "nothing, paths start from the arm's measured joints; the oracle in the suite table above).",
        "",
        *notes,
        "",
        markdown_table(table, list(table[0])),
        "",
    ]


INSERTION_TASKS = ("PegInsertionSide-v1", "PlugCharger-v1")


# Pairs at an equal training time rather than an equal number of steps: the RVT baseline's 96 px
# views make its step ~1.45x slower, so at the recipe's two-hour cap it gets fewer steps.
EQUAL_TIME_PAIRS = {"cpu-small_d40_10000": "rvt-small_d40_8000"}


def comparison_lines(finals: dict, recipes: dict | None = None) -> list[str]:
    """VIHE against the RVT baseline on the tasks both ran, for every pair of recipes that differ
    only in the preset (``cpu-small<suffix>`` and ``rvt-small<suffix>``: the same demonstrations,
    settings and seeds), at their latest step and under every acting change both were evaluated
    with (``recipe.py --act-set``, the same key): the lead on the mean and on the insertion tasks."""
    lines = []
    for config in sorted(finals):
        if not config.startswith("cpu-small"):
            continue
        baseline = EQUAL_TIME_PAIRS.get(config, "rvt-small" + config.removeprefix("cpu-small"))
        if baseline not in finals:
            continue
        (step, vihe), (rvt_step, rvt) = finals[config], finals[baseline]
        pairs = [("", vihe, rvt)]
        if recipes:
            ours, theirs = recipes[config].get("evaluations", {}), recipes[baseline].get("evaluations", {})
            pairs += [
                (key.partition("+")[2], ours[key], theirs[key.replace(step, rvt_step, 1)])
                for key in ours
                if key.startswith(step + "+") and key.replace(step, rvt_step, 1) in theirs
            ]
        budget = None
        if config in EQUAL_TIME_PAIRS and recipes:
            budget = (training_minutes(recipes[config]), training_minutes(recipes[baseline]))
        for change, v, r in pairs:
            line = _lead_line(config, baseline, v, r, change, budget)
            if line:
                lines += [line, ""]
    return lines


def _lead_line(
    config: str, baseline: str, vihe: dict, rvt: dict, change: str, minutes: tuple | None = None
) -> str | None:
    common = sorted(set(vihe.get("tasks", {})) & set(rvt.get("tasks", {})))
    if not common:
        return None

    def mean(e, tasks):
        return sum(e["tasks"][t]["success"] for t in tasks) / len(tasks)

    lead = 100 * (mean(vihe, common) - mean(rvt, common))
    both = f", both acting with `{change.replace('+', ', ')}`" if change else ""
    same = "recipe and seeds"
    if minutes is not None:
        same = f"seeds and equal training time ({minutes[0]:.0f} and {minutes[1]:.0f} min)"
    line = (
        f"VIHE (`{config}`) minus the RVT baseline (`{baseline}`), same demonstrations, {same}{both}: "
        f"**{lead:+.0f} points** on the mean of {len(common)} tasks"
    )
    insertion = [t for t in INSERTION_TASKS if t in common]
    if insertion:
        lead_i = 100 * (mean(vihe, insertion) - mean(rvt, insertion))
        line += f", **{lead_i:+.0f} points** on the insertion tasks"
    return line + "."
