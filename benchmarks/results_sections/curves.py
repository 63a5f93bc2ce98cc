"""Learning curves: closed-loop success against training samples and minutes, and the offline
error against steps (each drawn to a PNG beside the document)."""

from __future__ import annotations

from pathlib import Path

from benchmarks.common import markdown_table
from benchmarks.results_sections.common import load, training_minutes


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


def offline_curve_section(out_dir: Path) -> list[str]:
    """Offline error against training steps (``experiments/learning_fixes/offline_curve.py``), one line per stage."""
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
            "episodes 4-5 (`experiments/learning_fixes/offline_curve.py`); minutes are pro rata of the row's "
            "training time."
        ),
        "",
        f"![offline error against steps]({png.name})",
        "",
        *lines,
        "",
    ]
