"""``benchmarks/results_doc.py``: the VIHE-RVT lead of recipe pairs, plain and under an acting change."""

from __future__ import annotations

from benchmarks.results_doc import comparison_lines


def _evaluation(rates: dict) -> dict:
    return {"tasks": {t: {"success": r} for t, r in rates.items()}}


def test_the_lead_is_given_per_pair_and_per_acting_change_both_ran():
    tasks = ("PickCube-v1", "PegInsertionSide-v1", "PlugCharger-v1")
    vihe = {
        "step_100": _evaluation(dict(zip(tasks, (1.0, 0.2, 0.0)))),
        "step_100+action.translation_decoding=local_mean": _evaluation(dict(zip(tasks, (1.0, 0.0, 0.0)))),
        "step_100+inference_stages=1": _evaluation(dict(zip(tasks, (0.5, 0.0, 0.0)))),  # VIHE only
    }
    rvt = {
        "step_100": _evaluation(dict(zip(tasks, (0.7, 0.0, 0.0)))),
        "step_100+action.translation_decoding=local_mean": _evaluation(dict(zip(tasks, (1.0, 0.3, 0.0)))),
    }
    recipes = {"cpu-small_x": {"evaluations": vihe}, "rvt-small_x": {"evaluations": rvt}, "cpu-small": {}}
    finals = {"cpu-small_x": ("step_100", vihe["step_100"]), "rvt-small_x": ("step_100", rvt["step_100"])}
    lines = [line for line in comparison_lines(finals, recipes) if line]
    assert len(lines) == 2  # the plain pair and the change both ran; not VIHE's own ablation
    assert "seeds: **+17 points** on the mean of 3 tasks" in lines[0]
    assert "**+10 points** on the insertion tasks" in lines[0]
    assert "both acting with `action.translation_decoding=local_mean`: **-10 points**" in lines[1]
    assert "**-15 points** on the insertion tasks" in lines[1]
    # without the recipes only the latest steps compare
    assert [line for line in comparison_lines(finals) if line] == lines[:1]
