"""Write ``docs/RESULTS.md`` (and its plots) from the JSON results under ``benchmarks/results``:
never typed by hand, so every figure in it traces back to a run.

    .venv/bin/python benchmarks/results_doc.py [--out docs/RESULTS.md]

Sections appear as their results exist; what has not been run is listed as such.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))
sys.path.insert(0, str(REPO))

from benchmarks.common import markdown_table
from benchmarks.episode_traces import evaluation_of

RESULTS = REPO / "benchmarks" / "results"


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score 95% interval of a binomial proportion (sound at 0 and n, unlike the normal one)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def rate(entry: dict) -> str:
    n = entry["episodes"]
    k = round(entry["success"] * n)
    lo, hi = wilson(k, n)
    return f"{entry['success']:.2f} [{lo:.2f}, {hi:.2f}] ({k}/{n})"


def load(name: str) -> dict | None:
    path = RESULTS / name
    return json.loads(path.read_text()) if path.is_file() else None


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


def expert_evaluation(recipes) -> dict:
    """The expert on the recipe's evaluation seeds (``recipe.py --oracle``), from any recipe that ran it."""
    return next((r["evaluations"]["oracle"] for r in recipes if "oracle" in r.get("evaluations", {})), {})


def training_minutes(recipe: dict) -> float:
    """Minutes a recipe trained: ``active_minutes`` where ``benchmarks/training_minutes.py``
    measured them (a sitting that was paused), else the sittings' wall-clock minutes."""
    return sum(t.get("active_minutes", t["minutes"]) for t in recipe.get("training", []))


def policy_section() -> tuple[list[str], dict]:
    recipes = {}
    for path in sorted(RESULTS.glob("recipe_*.json")):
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
            f"{p['demos']} demonstrations per task, {step.replace('_', ' ')} of {p['steps']}, "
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
    tasks = sorted({t for _, e in finals.values() for t in e.get("tasks", {})})
    oracle = expert_evaluation(recipes.values())
    rows = []
    for task in tasks:
        row = {"task": task.removesuffix("-v1")}
        for config, (_, e) in finals.items():
            row[config] = rate(e["tasks"][task]) if task in e.get("tasks", {}) else "not run"
        expert = oracle.get("tasks", {}).get(task)
        row["expert, same seeds"] = f"{expert['expert_success']:.2f} ({expert['seeds']})" if expert else "not run"
        rows.append(row)
    mean = {"task": "mean"}
    for config, (_, e) in finals.items():
        done = e.get("tasks", {})
        mean[config] = f"{sum(t['success'] for t in done.values()) / max(1, len(done)):.2f} ({len(done)} tasks)"
    experts = [e["expert_success"] for e in oracle.get("tasks", {}).values()]
    mean["expert, same seeds"] = f"{sum(experts) / len(experts):.2f}" if experts else "not run"
    rows.append(mean)
    lines += ["", markdown_table(rows, list(rows[0])), "", *comparison_lines(finals, recipes)]
    return lines, recipes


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
            f"{prov['protocol']['demos']} demonstrations per task, {training_minutes(recipe):.0f} min of training; "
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
    oracle = expert_evaluation(json.loads(f.read_text()) for f in sorted(RESULTS.glob("recipe_*.json")))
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


def provenance_evaluation(prov: dict) -> tuple[str, str, dict, dict | None]:
    """Where a shipped policy's ``provenance.json`` says it was evaluated: ``(recipe JSON path,
    evaluation key, the recipe's results, the evaluation or None)``."""
    import shlex

    argv = shlex.split(prov["command"])
    config = prov["protocol"]["config"]
    json_path = argv[argv.index("--json") + 1] if "--json" in argv else f"benchmarks/results/recipe_{config}.json"
    recipe = json.loads((REPO / json_path).read_text())
    key = f"step_{prov['checkpoint_step']}" + "".join(f"+{o}" for o in prov.get("acting", []))
    return json_path, key, recipe, recipe.get("evaluations", {}).get(key)


INSERTION_TASKS = ("PegInsertionSide-v1", "PlugCharger-v1")
# Pairs at an equal training time rather than an equal number of steps: the RVT baseline's 96 px
# views make its step ~1.45x slower, so at the recipe's two-hour cap it gets fewer steps.
EQUAL_TIME_PAIRS = {"cpu-small_d40_10000": "rvt-small_d40_8000"}


def comparison_lines(finals: dict, recipes: dict | None = None) -> list[str]:
    """VIHE against the RVT baseline on the tasks both ran, for every pair of recipes that differ
    only in the preset (``cpu-small<suffix>`` and ``rvt-small<suffix>``: the same demonstrations,
    settings and seeds), at their latest step and under every acting change both were evaluated
    with (``recipe.py --act-set``, the same key). The issue's targets are a lead of 10 points on the
    mean and 15 on the insertion tasks."""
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
        f"**{lead:+.0f} points** on the mean of {len(common)} tasks (target: +10)"
    )
    insertion = [t for t in INSERTION_TASKS if t in common]
    if insertion:
        lead_i = 100 * (mean(vihe, insertion) - mean(rvt, insertion))
        line += f", **{lead_i:+.0f} points** on the insertion tasks (target: +15)"
    return line + "."


def curve_points(recipe: dict) -> list[dict]:
    """A recipe's plain checkpoint evaluations, by step: ``step``, ``samples``, ``minutes`` and
    ``mean`` success (``tasks`` evaluated). Minutes at a checkpoint are the run's training minutes
    (:func:`training_minutes`) times the fraction of its trained steps: a run's pace is steady
    within a sitting, and the events that time each step are not in the repository."""
    from vihe.training.config import load_train_config

    protocol = recipe["protocol"]
    # Samples, not steps: the recipes differ in batch size (``training.batch_size`` in their --set).
    batch = load_train_config(protocol["config"], protocol.get("set", [])).training.batch_size
    trained = max((t["steps"] for t in recipe.get("training", [])), default=0)
    minutes = training_minutes(recipe)
    points = []
    for key, e in recipe.get("evaluations", {}).items():
        # "+key=value": an acting override (ablation), not the curve; "oracle": the expert
        if "mean" not in e or "+" in key or not key.startswith("step_"):
            continue
        step = int(key.split("_")[1])
        points.append(
            {
                "step": step,
                "samples": step * batch,
                "minutes": minutes * step / trained if trained else None,
                "mean": e["mean"],
                "tasks": len(e.get("tasks", {})),
            }
        )
    return sorted(points, key=lambda p: p["step"])


def curve_section(recipes: dict, out_dir: Path) -> list[str]:
    points = {config: curve_points(r) for config, r in recipes.items()}
    points = {c: p for c, p in points.items() if p}  # a single point (only the final step) still shows
    if not any(len(p) >= 2 for p in points.values()):
        return ["## Learning curves", "", "Not enough evaluated checkpoints yet (`recipe.py --checkpoints ...`).", ""]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (by_samples, by_minutes) = plt.subplots(1, 2, figsize=(9.5, 3.6), sharey=True)
    for config, p in points.items():
        style = {"marker": "o", "label": config, "linestyle": "-" if len(p) > 1 else "none"}
        by_samples.plot([q["samples"] / 1000 for q in p], [q["mean"] for q in p], **style)
        timed = [q for q in p if q["minutes"] is not None]
        by_minutes.plot([q["minutes"] for q in timed], [q["mean"] for q in timed], **style)
    by_samples.set_xlabel("training samples (thousands)")
    by_minutes.set_xlabel("training minutes (this 2-core CPU)")
    by_samples.set_ylabel("mean success (10 tasks, 25 seeds each)")
    by_samples.set_ylim(0, 1)
    for ax in (by_samples, by_minutes):
        ax.grid(alpha=0.3)
    by_minutes.legend(loc="center left", bbox_to_anchor=(1.02, 0.5), fontsize=8)
    fig.tight_layout()
    png = out_dir / "learning_curve.png"
    fig.savefig(png, dpi=120)
    rows = [
        {
            "recipe": config,
            "step": q["step"],
            "samples": q["samples"],
            "minutes": f"{q['minutes']:.0f}" if q["minutes"] is not None else "-",
            "mean success": f"{q['mean']:.3f}" + (f" ({q['tasks']} tasks)" if q["tasks"] != 10 else ""),
        }
        for config, p in points.items()
        if len(p) > 1
        for q in p
    ]
    return [
        "## Learning curves",
        "",
        f"![mean closed-loop success against training samples and minutes]({png.name})",
        "",
        (
            "Every evaluated checkpoint of a recipe (plain argmax acting; the same 25 seeds per task as its"
            " final row). Minutes at a checkpoint: the run's training minutes times its share of the steps."
        ),
        "",
        markdown_table(rows, list(rows[0])) if rows else "",
        "",
    ]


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
            evaluation = attach_traces(RESULTS / f"recipe_{config}.json", key, evaluation)
            if not has_traces(evaluation):
                continue
            rows = [task_summary(task, entry) for task, entry in sorted(evaluation["tasks"].items())]
        lines += [f"`{config}` at {key.replace('_', ' ')}:", "", markdown_table(rows, list(rows[0])), ""]
    for path in sorted(RESULTS.glob("grasp_turn_*.json")):  # `vihe sim eval --json` of a shipped policy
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


def offline_section(
    name: str = "learning_protocol_1200.json",
    title: str = "Offline: RLBench open_drawer (1200-step protocol)",
    command: str = "benchmarks/learning_protocol.py --steps 1200",
) -> list[str]:
    """Per-stage errors of ``benchmarks/learning_protocol.py`` rows on the unseen episodes 4-5
    (all 25 sample starts): median translation / mean rotation, and the share within 1 cm and 10°."""
    r = load(name)
    if r is None:
        return []
    rows = []
    for variant, v in r["variants"].items():
        a = v.get("all_frames", v)
        row = {
            "row": variant + (f" ({v['steps']} steps, {v['train_minutes']:.0f} min)" if v.get("train_minutes") else "")
        }
        for s in (0, 1, 2):
            st = a.get(f"stage{s}")
            row[f"stage {s} cm / deg / within"] = (
                f"{st['trans_err_cm_median']:.1f} / {st['rot_err_deg_mean']:.1f} / {st['within_1cm_10deg']:.2f}"
                if st
                else "-"
            )
        last = a.get("stage2") or a.get("stage0")
        row["open accuracy (last stage)"] = f"{last['open_acc']:.2f}" if last else "-"
        rows.append(row)
    return [
        f"## {title}",
        "",
        (
            "Median translation error (cm) / mean rotation error (deg) / share of decisions within 1 cm and 10°,"
            f" per stage, on all 25 sample starts of the unseen episodes 4-5 (`{command}`; episodes 0-3 train)."
        ),
        "",
        markdown_table(rows, list(rows[0])),
        "",
    ]


def lr_sweep_section() -> list[str]:
    """``cpu-small``'s optimisation settings, from ``benchmarks/lr_sweep.py``."""
    if load("lr_sweep.json") is None:
        return []
    from benchmarks.lr_sweep import SAMPLES, table

    return [
        "## Offline: learning rate, warm-up and batch size (`benchmarks/lr_sweep.py`)",
        "",
        (
            f"`cpu-small` on open_drawer episodes 0-3, {SAMPLES} samples per row (steps = samples / batch), "
            "evaluated on every sample start of the unseen episodes 4-5: median translation (cm) / mean "
            "rotation (deg) per stage; stage 2's share within 1 cm and 10 deg and its open accuracy; stage 2 "
            "on the keyframe decisions alone."
        ),
        "",
        table(),
        "",
    ]


def offline_curve_section(out_dir: Path) -> list[str]:
    """Offline error against training steps (``benchmarks/offline_curve.py``), one line per stage."""
    r = load("offline_curve.json")
    if r is None or not r.get("rows"):
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(8, 3.2))
    lines = []
    for (name, row), style in zip(r["rows"].items(), ("-", "--", ":", "-.")):
        points = sorted((int(k), v) for k, v in row["points"].items())
        steps = [k for k, _ in points]
        for s, colour in zip(range(3), ("tab:blue", "tab:orange", "tab:green")):
            key = f"stage{s}"
            for ax, metric in ((ax_t, "trans_err_cm_median"), (ax_r, "rot_err_deg_mean")):
                label = f"stage {s}" if style == "-" and ax is ax_t else None
                values = [v["all_frames"][key][metric] for _, v in points]
                ax.plot(steps, values, style, color=colour, marker="o", ms=3, label=label)
        last = points[-1][1]
        lines.append(
            f"- `{name}` ({', '.join(row['set'])}; line style {style!r}): at step {points[-1][0]} "
            f"({last['minutes']:.0f} min) stage 0 / 1 / 2 "
            + ", ".join(f"{last['all_frames'][f'stage{s}']['trans_err_cm_median']:.1f}" for s in range(3))
            + " cm, "
            + ", ".join(f"{last['all_frames'][f'stage{s}']['rot_err_deg_mean']:.1f}" for s in range(3))
            + "°."
        )
    ax_t.set_xlabel("training steps")
    ax_t.set_ylabel("median translation error (cm)")
    ax_r.set_xlabel("training steps")
    ax_r.set_ylabel("mean rotation error (deg)")
    ax_t.legend()
    fig.tight_layout()
    png = out_dir / "offline_curve.png"
    fig.savefig(png, dpi=120)
    return [
        "## Offline learning curve: RLBench open_drawer",
        "",
        (
            "`cpu-small` on episodes 0-3, every 200 steps evaluated on every sample start of the unseen "
            "episodes 4-5 (`benchmarks/offline_curve.py`); minutes are pro rata of the row's training time."
        ),
        "",
        f"![offline error against steps]({png.name})",
        "",
        *lines,
        "",
    ]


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
    """Per ``benchmarks/ablations.py`` row of ``table`` (name -> switches): its table row, or its
    name among the missing; and its final evaluation by name."""
    from benchmarks.ablations import TASKS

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
    """``benchmarks/ablations.py`` rows: each switch retrained on the 4-task subset at one budget;
    then its candidate rows (changes beyond the paper) that have run."""
    from benchmarks.ablations import CANDIDATES, ROWS

    rows, missing, finals_by_row = _retrained_rows(ROWS)
    lines = ["### Retrained ablations (4-task subset, equal budget)", ""]
    if rows:
        lines += [
            (
                "`benchmarks/ablations.py`: each row the recipe's settings with one switch, trained on 20 "
                "demonstrations of each task for the same minutes, evaluated on the recipe's seeds."
            ),
            "",
            markdown_table(rows, list(rows[0])),
            "",
        ]
        lines += [ablation_ordering(finals_by_row), ""]
    if missing:
        lines += [f"Not run yet: {', '.join(missing)} (`benchmarks/ablations.py --only ...`).", ""]
    extra, _, _ = _retrained_rows({"full": ROWS["full"], **CANDIDATES})
    if len(extra) > 1:
        lines += [
            (
                "Changes beyond the paper on the same protocol (`benchmarks/ablations.py --only NAME`), "
                "against the full row:"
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


def oracle_precision_section() -> list[str]:
    """``benchmarks/oracle_precision.py``: the oracle with its keyposes rounded to action classes."""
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
            "`benchmarks/oracle_precision.py`: the oracle's keyposes rounded as a policy's action classes "
            "round them (rotations to world-frame Euler classes, positions to a world-aligned grid); "
            "counted on the seeds the expert solved."
        ),
        "",
        markdown_table(rows, list(rows[0])),
        "",
    ]


def rig_turn_section() -> list[str]:
    """``benchmarks/rig_turn_probe.py``: do the relative heads read their rig's turn, and is the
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
        "## Do the relative stages read their rig's turn? (`benchmarks/rig_turn_probe.py`)",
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


def refinement_rows_section() -> list[str]:
    """``benchmarks/refinement_rows.py``: switches aimed at the refinement stages' rotation, offline."""
    if load("refinement_rows.json") is None:
        return []
    from benchmarks.refinement_rows import table

    return [
        "## Offline: the refinement stages' rotation (`benchmarks/refinement_rows.py`)",
        "",
        (
            "`cpu-small`, the 1200-step protocol at the preset's settings, every sample start of the unseen "
            "episodes 4-5: median translation (cm) / mean rotation (deg) per stage. The full-circle rows are "
            "`lr_sweep.py`'s preset rows on the same code path (one row at a time on 2 threads; the span rows "
            "ran two at a time, one thread each, or beside other jobs, hence their minutes)."
        ),
        "",
        table(),
        "",
    ]


def decoding_section() -> list[str]:
    """``benchmarks/decoding_offline.py``: acting-time decoding switches of the shipped policy."""
    r = load("decoding_offline.json")
    if r is None:
        return []
    rows = []
    for name, row in r["rows"].items():
        for data, report in row["data"].items():
            entry = {"decoding": name, "keyframes of": Path(data).name, "n": report["samples"]}
            for s in (0, 1, 2):
                st = report.get(f"stage{s}")
                if st:
                    entry[f"stage {s} cm median / mean"] = (
                        f"{st['trans_err_cm_median']:.2f} / {st['trans_err_cm_mean']:.2f}"
                    )
            rows.append(entry)
    return [
        "## Offline: translation decoding of the shipped policy (`benchmarks/decoding_offline.py`)",
        "",
        (
            f"`{r['policy']}`, the same weights, on the keyframes of its own training demonstrations "
            "(`outputs/recipe/demos`, made by `benchmarks/recipe.py`): the grid's best candidate (`argmax`) "
            "against its sub-pixel refinement (`action.translation_decoding=local_mean`)."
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=str(REPO / "docs" / "RESULTS.md"))
    args = parser.parse_args()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    policy, recipes = policy_section()
    lines = [
        "# Results",
        "",
        "Generated by `benchmarks/results_doc.py` from `benchmarks/results/*.json`; do not edit by hand.",
        "",
        *suite_section(),
        *shipped_section(),
        *reevaluation_section(),
        *policy,
        *curve_section(recipes, out.parent),
        *traces_section(recipes),
        *offline_section(),
        *offline_section(
            "learning_protocol_recipe.json",
            "Offline: RLBench open_drawer with the closed-loop recipe's settings",
            "benchmarks/learning_protocol.py --set training.batch_size=8 --set training.warmup_steps=200",
        ),
        *lr_sweep_section(),
        *offline_curve_section(out.parent),
        *refinement_rows_section(),
        *rig_turn_section(),
        *oracle_precision_section(),
        *decoding_section(),
        *latency_section(),
        *ablation_section(recipes),
    ]
    tmp = out.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines))
    tmp.replace(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
