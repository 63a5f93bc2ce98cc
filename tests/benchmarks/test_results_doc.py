"""``benchmarks/results_sections``: the VIHE-RVT lead of recipe pairs (plain and under an acting
change), the shipped, curve and rig-turn sections."""

from __future__ import annotations

import json

from benchmarks.results_sections.closed_loop import acting_change_lines, comparison_lines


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


def test_acting_change_tables_take_each_recipes_latest_step_and_skip_lone_changes():
    change = "action.test_time_yaws_deg=[-20,-10,10,20]"
    recipes = {
        "a": {
            "evaluations": {  # plain and changed rows; the later change wins
                "step_10": _evaluation({"PickCube-v1": 0.0}),
                f"step_5+{change}": _evaluation({"PickCube-v1": 0.2}),
                f"step_10+{change}": _evaluation({"PickCube-v1": 0.6}),
                "step_10+inference_stages=1": _evaluation({"PickCube-v1": 0.1}),  # one recipe only
            }
        },
        "b": {"evaluations": {f"step_7+{change}": _evaluation({"PickCube-v1": 1.0, "PushCube-v1": 0.5})}},
        "c": {"evaluations": {"oracle": {"tasks": {}}}},
    }
    for r in recipes.values():
        for e in r["evaluations"].values():
            for t in e["tasks"].values():
                t["episodes"] = 5
    lines = acting_change_lines(recipes)
    assert sum(line.startswith("Acting with") for line in lines) == 1
    assert f"`{change}` (`a` step 10, `b` step 7;" in lines[0]
    table = "\n".join(lines)
    assert "| PickCube | 0.60 " in table and "| PushCube | not run | 0.50 " in table
    assert "| mean | 0.60 (1 tasks) | 0.75 (2 tasks) |" in table


def test_an_equal_time_pair_is_compared_across_different_step_counts():
    from benchmarks.results_sections.closed_loop import EQUAL_TIME_PAIRS

    config, baseline = next(iter(EQUAL_TIME_PAIRS.items()))
    tasks = ("PickCube-v1", "PlugCharger-v1")
    change = "+action.test_time_yaws_deg=[-20,-10,10,20]"
    vihe = {
        "step_10": _evaluation(dict(zip(tasks, (1.0, 0.4)))),
        "step_10" + change: _evaluation(dict(zip(tasks, (1.0, 0.6)))),
    }
    rvt = {
        "step_7": _evaluation(dict(zip(tasks, (0.6, 0.0)))),
        "step_7" + change: _evaluation(dict(zip(tasks, (0.8, 0.2)))),
    }
    recipes = {
        config: {"evaluations": vihe, "training": [{"minutes": 120.0, "active_minutes": 80.0}, {"minutes": 20.0}]},
        baseline: {"evaluations": rvt, "training": [{"minutes": 99.0}]},
    }
    finals = {config: ("step_10", vihe["step_10"]), baseline: ("step_7", rvt["step_7"])}
    lines = [line for line in comparison_lines(finals, recipes) if line]
    assert len(lines) == 2  # plain, and the change both ran (each at its own latest step)
    assert "equal training time (100 and 99 min)" in lines[0]  # the paused sitting counts its active minutes
    assert "**+40 points** on the mean of 2 tasks" in lines[0] and "**+40 points** on the insertion" in lines[0]
    assert "**+30 points** on the mean" in lines[1] and "**+40 points** on the insertion" in lines[1]


def test_the_shipped_table_reads_the_evaluation_each_provenance_names(tmp_path):
    import json

    from benchmarks.results_sections.closed_loop import shipped_section

    change = "+action.test_time_yaws_deg=[-20,-10,10,20]"
    recipe = {
        "protocol": {"config": "cpu-small", "demos": 4, "steps": 10},
        "training": [{"minutes": 50.0, "active_minutes": 30.0}],
        "evaluations": {
            "step_10": {"eval_seed": 7, "episodes": 4, "tasks": {"PickCube-v1": {"success": 0.25, "episodes": 4}}},
            "step_10" + change: {
                "eval_seed": 7,
                "episodes": 4,
                "tasks": {"PickCube-v1": {"success": 0.75, "episodes": 4}},
            },
        },
    }
    results = tmp_path / "recipe_x.json"
    results.write_text(json.dumps(recipe))
    (tmp_path / "vihe").mkdir()
    provenance = {
        "command": f"python -m benchmarks.recipe --json {results} --act-set '{change[1:]}' --ship vihe",
        "checkpoint_step": 10,
        "acting": [change[1:]],
        "protocol": recipe["protocol"],
    }
    (tmp_path / "vihe" / "provenance.json").write_text(json.dumps(provenance))
    text = "\n".join(shipped_section(tmp_path))
    assert "| PickCube | 0.75 [0.30, 0.95] (3/4) |" in text  # the shipped acting, not the plain 0.25
    assert "30 min of training" in text and "from seed 7" in text
    assert "pretrained:rvt" not in text  # no baseline shipped under that root


def test_the_reevaluation_sits_beside_the_shipped_evaluation(tmp_path):
    import json

    from benchmarks.results_sections.closed_loop import reevaluation_section

    recipe = {
        "protocol": {"config": "cpu-small", "demos": 4, "steps": 10},
        "evaluations": {"step_10": {"tasks": {"PickCube-v1": {"success": 0.25, "episodes": 4}}}},
    }
    (tmp_path / "recipe_x.json").write_text(json.dumps(recipe))
    (tmp_path / "vihe").mkdir()
    provenance = {"command": f"recipe.py --json {tmp_path / 'recipe_x.json'}", "checkpoint_step": 10}
    (tmp_path / "vihe" / "provenance.json").write_text(json.dumps({**provenance, "protocol": recipe["protocol"]}))
    report = {"seed": 7, "max_keyframe_steps": 15, "tasks": {"PickCube-v1": {"success": 0.5, "episodes": 4}}}
    assert reevaluation_section(tmp_path, tmp_path) == []  # nothing re-run yet
    (tmp_path / "shipped_eval_vihe.json").write_text(json.dumps(report))
    text = "\n".join(reevaluation_section(tmp_path, tmp_path))
    assert "| PickCube | 0.25 [0.05, 0.70] (1/4) | 0.50 [0.15, 0.85] (2/4) |" in text
    assert "| mean | 0.25 | 0.50 |" in text and "--seed 7 --max-keyframe-steps 15" in text
    assert "RVT" not in text  # the baseline was not re-run


def test_curve_points_are_the_plain_checkpoints_in_samples_and_minutes():
    from benchmarks.results_sections.curves import curve_points

    recipe = {
        "protocol": {"config": "cpu-small", "set": ["training.batch_size=8"], "tasks": [], "demos": 1, "steps": 10},
        "training": [{"steps": 6, "minutes": 50.0, "active_minutes": 30.0}, {"steps": 10, "minutes": 20.0}],
        "evaluations": {
            "step_10": {"mean": 0.6, "tasks": {"a": {}, "b": {}}},
            "step_5": {"mean": 0.4, "tasks": {"a": {}}},
            "step_5+inference_stages=1": {"mean": 0.1},  # an acting change: not on the curve
            "oracle": {"mean": 1.0},
            "step_8": {"tasks": {}},  # started, not finished: no mean yet
        },
    }
    points = curve_points(recipe)
    assert [p["step"] for p in points] == [5, 10]
    assert [p["samples"] for p in points] == [40, 80]  # batch 8 from the recipe's --set
    assert [p["minutes"] for p in points] == [25.0, 50.0]  # 30 active + 20 minutes over 10 steps
    assert [(p["mean"], p["tasks"]) for p in points] == [(0.4, 1), (0.6, 2)]


def test_the_rig_turn_section_has_a_row_per_probed_policy(monkeypatch):
    import benchmarks.results_sections.diagnostics as doc

    readout = {"correlation": 0.5, "mae": 12.0, "mae_constant": 17.1}
    probe = {"1": {"gain": 0.0, "readout": readout}, "2": {"gain": 0.25, "readout": readout}}
    data = {
        "data": "demos",
        "probe": "probe command",
        "runs": {
            "trained": {
                "what": "a run",
                "steps": 10,
                "probe": probe,
                "rotation_loss_last_200_steps": {"1": 2.5, "2": 2.4},
            },
            "shipped": {"what": "the shipped one", "probe": probe},
        },
    }
    monkeypatch.setattr(doc, "load", lambda name: data if name == "rig_turn_readout.json" else None)
    lines = doc.rig_turn_section()
    table = [row for line in lines for row in line.splitlines() if row.startswith("| `")]
    assert len(table) == 2
    assert (
        "`trained`: a run, 10 steps | 0.00 / 0.25 | 0.50 / 0.50 | 12.0° (17.1°) / 12.0° (17.1°) | 2.50 / 2.40 |"
        in table[0]
    )
    assert table[1].endswith("| - |")


def test_insertion_keyframe_rows_name_every_stage_and_axis():
    from benchmarks.results_sections.precision import insertion_keyframes_rows

    def stage(rot, axes):
        return {
            "rot_err_deg_mean": rot,
            "rot_err_deg_median": rot - 1,
            "rot_err_axes_deg_median": axes,
            "rot_err_axes_deg_p90": [2 * a for a in axes],
            "trans_err_cm_median": 1.234,
            "within_3mm_2.5deg": 0.25,
        }

    report = {"samples": 7, "stage1": stage(8.0, [0.1, 0.2, 5.0]), "stage0": stage(9.0, [0.1, 0.2, 6.0])}
    report["ensemble"] = stage(6.0, [0.1, 0.2, 4.0])
    rows = insertion_keyframes_rows({"policies": {"pretrained": {"PlugCharger-v1": report}}})
    assert [r["stage"] for r in rows] == ["stage0", "stage1", "ensemble"]  # stages in order, the consensus last
    assert rows[0]["rotation mean / median (deg)"] == "9.0 / 8.0"
    assert rows[0]["per axis x / y / z, median (p90)"] == "0.1 (0.2) / 0.2 (0.4) / 6.0 (12.0)"
    assert rows[1]["task"] == "PlugCharger" and rows[1]["samples"] == 7 and rows[1]["within 3 mm and 2.5°"] == "0.25"


def _report(successes: dict[str, int], episodes: int = 25) -> dict:
    return {"tasks": {t: {"success": k / episodes, "episodes": episodes} for t, k in successes.items()}}


def test_robustness_rows_pool_the_tasks_a_factor_takes_and_drop_against_the_same_tasks():
    from benchmarks.results_sections.robustness import per_task_rows, robustness_rows

    reports = {
        ("vihe", "none"): _report({"PickCube-v1": 25, "StackCube-v1": 20}),
        ("rvt", "none"): _report({"PickCube-v1": 20, "StackCube-v1": 10}),
        ("vihe", "object_size"): _report({"PickCube-v1": 20}),  # the one task it applies to
        ("rvt", "object_size"): _report({"PickCube-v1": 20}),
        ("vihe", "light"): _report({"PickCube-v1": 0, "StackCube-v1": 0}),  # RVT's not run
        ("rvt", "table_color"): _report({"PickCube-v1": 0, "StackCube-v1": 0}),  # VIHE's not run: no row
    }
    rows = robustness_rows(reports)
    assert [r["condition"] for r in rows] == ["unperturbed", "`light`", "`object_size`"]
    plain, light, size = rows
    assert light["RVT [95% CI]"] == "not run" and light["VIHE change (kept)"] == "-90 pts (0.00)"
    assert light["VIHE - RVT"] == "-"
    assert plain["tasks"] == "all 2" and plain["VIHE [95% CI]"].startswith("0.90 [0.79, 0.96]")
    assert plain["VIHE - RVT"] == "+30 pts"
    assert size["tasks"] == "PickCube"
    assert size["VIHE change (kept)"] == "-20 pts (0.80)"  # 25/25 -> 20/25 on PickCube, not 45/50
    assert size["RVT change (kept)"] == "+0 pts (1.00)" and size["VIHE - RVT"] == "+0 pts"
    variants = {
        **reports,
        ("vihe", "light+outliers"): _report({"PickCube-v1": 25, "StackCube-v1": 15}),  # RVT's not run
    }
    (variant,) = robustness_rows(variants, ["light+outliers", "object_size+outliers"])
    assert variant["condition"] == "`light`, acting with `outliers`" and variant["RVT [95% CI]"] == "not run"
    assert variant["VIHE change (kept)"] == "-10 pts (0.89)" and variant["VIHE - RVT"] == "-"  # against plain none
    table = per_task_rows(reports)
    assert table[0] == {"task": "PickCube", "none": "25 / 20", "light": "0 / -", "object_size": "20 / 20"}
    assert table[1] == {"task": "StackCube", "none": "20 / 10", "light": "0 / -", "object_size": "-"}


def test_trained_variants_show_how_each_was_trained_and_the_shipped_rows_once(tmp_path, monkeypatch):
    from benchmarks.results_sections import precision

    def stage(rot):
        axes = {"rot_err_axes_deg_median": [0.1, 0.2, rot], "rot_err_axes_deg_p90": [0.2, 0.4, 2 * rot]}
        return {"rot_err_deg_mean": rot, "rot_err_deg_median": rot, **axes, "trans_err_cm_median": 1.0} | {
            "within_3mm_2.5deg": 0.0
        }

    def result(name, rot, trained):
        policies = {
            n: {"PegInsertionSide-v1": {"samples": 5, "stage0": stage(r)}}
            for n, r in (("pretrained", 9.0), (name, rot))
        }
        return {"data": ["outputs/demos70000/PegInsertionSide-v1"], "trained": trained, "policies": policies}

    window = {"rotation_reader": "window", "step": 800, "init_from": "pretrained", "init_reshaped": "fresh"}
    window["tensors"] = {"loaded": 81, "fresh": 24, "reshaped": 6, "widened": 0}
    turned = window | {"in_hand_turns": "[0, 0, 60]° uniform about the world", "decision_weights": [3.0]}
    files = [tmp_path / "a.json", tmp_path / "b.json"]
    trained = {"pretrained": {"step": 10000}, "window-800": window, "turned-800": turned}
    files[0].write_text(json.dumps(result("window-800", 7.0, trained)))
    files[1].write_text(json.dumps(result("old", 8.0, {})))  # written before results recorded their training
    monkeypatch.setattr(precision, "result_paths", lambda pattern: files)
    text = "\n".join(precision.fine_tuned_keyframes_section())
    # only variants get a training row; one recorded before turns and weights were shows "-" for them
    assert "| `window-800` | 800 | window | pretrained | - | - | 81 / 30 / 0 |" in text
    assert (
        "| `turned-800` | 800 | window | pretrained | [0, 0, 60]° uniform about the world | 3 | 81 / 30 / 0 |" in text
    )
    assert text.count("| `pretrained` | PegInsertion") == 1 and "| `old` | PegInsertion" in text
    assert "demos70000/PegInsertionSide-v1" in text


def test_randomised_rows_set_the_fine_tuned_vihe_beside_the_shipped_one_on_the_same_tasks():
    from benchmarks.results_sections.robustness import randomised_rows

    reports = {
        ("vihe", "none"): _report({"PickCube-v1": 25, "StackCube-v1": 20}),
        ("vihe-dr", "none"): _report({"PickCube-v1": 24, "StackCube-v1": 20}),
        ("vihe", "table_color"): _report({"PickCube-v1": 5, "StackCube-v1": 2}),
        ("vihe-dr", "table_color"): _report({"PickCube-v1": 22, "StackCube-v1": 18}),
        ("vihe", "object_size"): _report({"PickCube-v1": 20}),
        ("vihe-dr", "object_size"): _report({"PickCube-v1": 24}),
        ("vihe", "object_size+denoise"): _report({"PickCube-v1": 21}),
        ("vihe-dr", "light"): _report({"PickCube-v1": 25, "StackCube-v1": 25}),  # the shipped one's not run: no row
    }
    rows = randomised_rows(reports)
    assert [r["condition"] for r in rows] == ["unperturbed", "`table_color`", "`object_size`"]
    plain, color, size = rows
    assert plain["randomised - shipped"] == "-2 pts" and plain["randomised change (kept)"] == "-"
    assert color["shipped VIHE"].startswith("0.14 ") and color["randomised VIHE"].startswith("0.80 ")
    assert color["randomised - shipped"] == "+66 pts" and color["randomised change (kept)"] == "-8 pts (0.91)"
    assert color["shipped, acting with `denoise`"] == "not run"
    assert size["tasks"] == "PickCube" and size["shipped, acting with `denoise`"].startswith("0.84 ")
    assert size["randomised change (kept)"] == "+0 pts (1.00)"  # 24/25 on PickCube unperturbed too
    assert randomised_rows({k: v for k, v in reports.items() if k != ("vihe-dr", "none")}) == []
    elsewhere = reports | {("vihe-dr", "light"): _report({"PushCube-v1": 25}), ("vihe", "light"): _report({})}
    assert "`light`" not in [r["condition"] for r in randomised_rows(elsewhere)]  # no task in common: no row
    narrow = reports | {("vihe", "table_color+denoise"): _report({"PickCube-v1": 9})}  # not on StackCube
    assert randomised_rows(narrow)[1]["shipped, acting with `denoise`"] == "not run"
    assert randomised_rows(narrow)[1]["tasks"] == "all 2"


def _language_report(task: str, successes: list[bool], variations: int = 4, instruction: str = "pick the {v}") -> dict:
    records = [
        {"seed": s, "variation": s % variations, "instruction": instruction.format(v=s % variations), "success": ok}
        for s, ok in enumerate(successes)
    ]
    k = sum(successes)
    return {"seed": 0, "tasks": {task: {"success": k / len(successes), "episodes": len(successes), "records": records}}}


def test_language_rows_split_success_by_variation_and_set_the_counterpart_beside():
    from benchmarks.results_sections.language import language_rows

    task = "PickColorCube-v1"
    own = [True] * 4 + [True, False, True, False]  # variation 1 and 3 fail once each
    reports = {
        ("vihe", "own"): _language_report(task, own),
        ("rvt", "own"): _language_report(task, [False] * 8),
        ("vihe", "shuffled"): _language_report(task, [False] * 6 + [True] * 2),
        ("vihe", "counterpart"): {"tasks": {"PickCube-v1": {"success": 0.96, "episodes": 25}}},
    }
    summary, per_variation = language_rows(reports)
    (row,) = summary
    # a second task with another counterpart shares the columns (one table)
    push = {**_language_report("PushColorCube-v1", own)["tasks"], **reports[("vihe", "own")]["tasks"]}
    two = {**reports, ("vihe", "own"): {"seed": 0, "tasks": push}}
    two[("vihe", "counterpart")] = {
        "tasks": {"PickCube-v1": {"success": 0.96, "episodes": 25}, "PushCube-v1": {"success": 0.5, "episodes": 25}}
    }
    rows, _ = language_rows(two)
    assert {r["task"]: r["VIHE counterpart"] for r in rows} == {
        "PickColorCube": "0.96 (PickCube)",
        "PushColorCube": "0.50 (PushCube)",
    }
    assert row["variations"] == 4 and row["VIHE own"].startswith("0.75 ") and row["VIHE shuffled"].startswith("0.25 ")
    assert (
        row["VIHE counterpart"] == "0.96 (PickCube)"
        and "RVT shuffled" not in row
        and row["RVT own"].startswith("0.00 ")
    )
    assert [(r["variation"], r["VIHE [95% CI]"].split(" (")[-1]) for r in per_variation] == [
        (0, "2/2)"),
        (1, "1/2)"),
        (2, "2/2)"),
        (3, "1/2)"),
    ]
    assert per_variation[1]["instruction"] == "pick the 1" and per_variation[1]["RVT [95% CI]"].endswith("(0/2)")
    assert language_rows({("vihe", "shuffled"): reports[("vihe", "shuffled")]}) == ([], [])  # no own: nothing yet
    # another policy the study ran (--policy NAME=SOURCE) joins under its name, after the shipped ones
    alone = language_rows({("vihe-lw", "own"): reports[("vihe", "own")], ("rvt", "own"): reports[("rvt", "own")]})
    assert list(alone[0][0])[2:] == ["RVT own", "vihe-lw own"]
    assert list(alone[1][0])[3:] == ["RVT [95% CI]", "vihe-lw [95% CI]"]


def test_a_recipe_says_what_it_trained_on_and_what_it_started_from():
    from benchmarks.results_sections.closed_loop import demonstrations

    assert demonstrations({"demos": 40, "set": []}) == "40 demonstrations"
    fine_tuned = {
        "demos": 40,
        "set": ["training.lr=1e-3", "training.init_from=pretrained"],
        "perturb": "all",
        "perturbed_demos": 30,
    }
    assert demonstrations(fine_tuned) == (
        "40 + 30 randomised (`--perturb all`) demonstrations (fine-tuned from `pretrained`)"
    )


def test_a_probe_row_says_what_it_changed_of_the_scenes_and_of_the_training():
    from benchmarks.results_sections.precision import _scene_label

    default = {"design": "vihe:window", "scenes": {"kinds": ["peg", "plug", "box"], "yaw_deg": 60.0, "tilt_deg": 10.0}}
    assert _scene_label(default) == ""
    preset = {"lr": 3e-3, "batch_size": 4, "warmup_steps": 100, "decision_weights": []}
    assert _scene_label({**default, "training_settings": preset, "init_from": None}) == ""
    fine_tuned = {
        "design": "vihe:window",
        "scenes": {"kinds": ["charger"], "yaw_deg": 60.0, "tilt_deg": 0.0},
        "extra_overrides": ["augmentation.in_hand_rotation_distribution=uniform"],
        "init_from": {"init_from": "pretrained", "loaded": 81, "reshaped": 6},
        "training_settings": {"lr": 1e-3, "batch_size": 8, "warmup_steps": 200, "init_reshaped": "fresh"},
    }
    assert _scene_label(fine_tuned) == (
        " [charger; yaw ±60°, tilt ±0°; `augmentation.in_hand_rotation_distribution=uniform`; "
        "from `pretrained` (6 reshaped tensors: fresh); lr 0.001, batch_size 8, warmup_steps 200]"
    )
    # a pool of scenes, or real demonstrations, and scene augmentation are named too
    pooled = {**default, "scene_pool": 40, "scene_augmentation": True}
    assert _scene_label(pooled) == " [a pool of 40 scenes; scene augmentation]"
    assert _scene_label({**default, "scene_pool": "fresh", "scene_augmentation": False}) == ""
    real = {
        "design": "reference:stage2_crop",
        "scenes": {"data": ["demos/PlugCharger-v1"], "eval_data": ["unseen/PlugCharger-v1"], "decision": 0},
        "scene_pool": None,
    }
    expected = " [decision 0 of demonstrations demos/PlugCharger-v1, held out on unseen/PlugCharger-v1]"
    assert _scene_label(real) == expected
