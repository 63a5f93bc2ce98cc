"""The language study's protocol: tasks, counterparts and the commands it runs."""

from __future__ import annotations

from experiments.language_grounding.study import TASKS, command
from vihe.cli import build_parser
from vihe.sim.maniskill import COLOR_TASKS
from vihe.sim.maniskill import TASKS as SHIPPED_TASKS


def test_every_colour_task_is_studied_beside_a_shipped_single_object_task():
    assert set(TASKS) == set(COLOR_TASKS) and set(TASKS.values()) <= set(SHIPPED_TASKS)


def test_the_commands_are_valid_vihe_sim_evals():
    for condition in ("own", "shuffled", "paraphrase", "counterpart"):
        args = build_parser().parse_args(command("rvt", condition, workers=2)[1:])
        assert args.policy == "pretrained:rvt" and args.seed == 400000 and args.episodes == 25
        if condition == "counterpart":
            assert args.tasks == list(TASKS.values()) and args.instructions == "own"
        else:
            assert args.tasks == list(TASKS) and args.instructions == condition


def test_another_policy_joins_with_its_source_and_acting_settings():
    policies = {"vihe-lang": "outputs/recipe/run-lang"}
    argv = command("vihe-lang", "shuffled", 2, policies, ("action.test_time_yaws_deg=[-10,10]",))
    args = build_parser().parse_args(argv[1:])
    assert args.policy == "outputs/recipe/run-lang" and args.instructions == "shuffled"
    assert args.set == ["action.test_time_yaws_deg=[-10,10]"]
    assert args.json.endswith("language_vihe-lang_shuffled.json")


def test_a_bad_option_stops_before_anything_runs():
    import pytest

    from experiments.language_grounding.study import main

    for argv in (
        ["--policy", "../x=run"],
        ["--policies", "nobody"],
        ["--policy", "rvt=outputs/other"],  # would pose as the shipped RVT's reports
        ["--policies", "vihe", "--set", "action.test_time_yaws_deg=[]"],
        ["--conditions", "loud"],
    ):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert any(word in str(stop.value) for word in ("--polic", "--set", "condition"))


def test_colour_swap_metrics_against_hand_computed_values():
    import numpy as np

    from experiments.language_grounding.colour_swap import swap_metrics

    truth = np.zeros((2, 3))
    # keyframe 0 follows the words: its own instruction (1) answers at the truth, the other 3 cm off;
    # keyframe 1 ignores them: both instructions answer 2 cm off (a tie: not "own closest")
    positions = np.array([[[0.03, 0, 0], [0, 0, 0]], [[0, 0.02, 0], [0, 0.02, 0]]])
    m = swap_metrics(positions, truth, np.array([1, 0]))
    assert m["keyframes"] == 2 and m["own_closest"] == 0.5
    assert np.isclose(m["spread_cm_mean"], 1.5) and np.isclose(m["spread_cm_median"], 1.5)
    assert np.isclose(m["own_error_cm_median"], 1.0)  # 0 and 2 cm
    assert np.isclose(m["other_error_cm_median"], 2.5)  # 3 and 2 cm
