"""Offline sections on RLBench open_drawer and on the demonstrations: per-stage errors of the
learning protocol, the optimiser sweep, the refinement switches and the translation decoding."""

from __future__ import annotations

from pathlib import Path

from benchmarks.common import markdown_table
from benchmarks.results_sections.common import load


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
        trained = f" ({v['steps']} steps, {v['train_minutes']:.0f} min)" if v.get("train_minutes") else ""
        if v.get("resumed_from_step"):  # a resumed row's minutes are its last sitting's
            trained = f" ({v['steps']} steps; the last {v['train_minutes']:.0f} min from step {v['resumed_from_step']})"
        row = {"row": variant + trained}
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
    """``cpu-small``'s optimisation settings, from ``experiments/learning_fixes/lr_sweep.py``."""
    if load("lr_sweep.json") is None:
        return []
    from experiments.learning_fixes.lr_sweep import SAMPLES, table

    return [
        "## Offline: learning rate, warm-up and batch size (`experiments/learning_fixes/lr_sweep.py`)",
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


def refinement_rows_section() -> list[str]:
    """``experiments/rotation_refinement/refinement_rows.py``:
    switches aimed at the refinement stages' rotation, offline."""
    if load("refinement_rows.json") is None:
        return []
    from experiments.rotation_refinement.refinement_rows import table

    return [
        "## Offline: the refinement stages' rotation (`experiments/rotation_refinement/refinement_rows.py`)",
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
    """``experiments/rotation_refinement/decoding_offline.py``: acting-time decoding switches of the shipped policy."""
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
        (
            "## Offline: translation decoding of the shipped policy "
            "(`experiments/rotation_refinement/decoding_offline.py`)"
        ),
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
