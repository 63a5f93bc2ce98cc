"""The study's protocol: which tasks each condition runs on, and the command it runs."""

from __future__ import annotations

import pytest

from experiments.robustness.study import CONDITIONS, TASKS, command, condition_tasks, main
from vihe.cli import build_parser


def test_each_condition_runs_on_the_tasks_that_take_it():
    assert condition_tasks("none") == condition_tasks("all") == list(TASKS)
    assert condition_tasks("object_size") == ["PickCube-v1", "PushCube-v1"]
    assert condition_tasks("receiver_color") == list(TASKS)  # every chosen task has a receiver
    assert CONDITIONS[0] == "none" and CONDITIONS[-1] == "all"


def test_the_command_is_a_valid_vihe_sim_eval_with_the_protocols_seeds():
    for condition in ("none", "depth_noise", "all"):
        argv = command("vihe", condition, workers=2)
        args = build_parser().parse_args(argv[1:])
        assert args.seed == 300000 and args.episodes == 25 and args.max_keyframe_steps == 15
        assert args.perturb == (None if condition == "none" else condition)
        assert args.json.endswith(f"vihe_{condition}.json")


def test_a_variant_adds_its_acting_overrides_to_the_condition():
    args = build_parser().parse_args(command("vihe", "depth_noise+outliers", workers=2)[1:])
    assert args.perturb == "depth_noise" and args.set == ["data.outlier_voxel=0.01", "data.outlier_min_points=8"]
    assert args.json.endswith("vihe_depth_noise+outliers.json")
    assert build_parser().parse_args(command("vihe", "none+outliers", workers=2)[1:]).perturb is None


def test_another_policy_joins_with_its_source_and_acting_settings():
    policies = {"vihe-dr": "outputs/recipe-dr/run-cpu-small"}
    argv = command("vihe-dr", "table_color+denoise", 2, policies, ("action.test_time_yaws_deg=[-10,10]",))
    args = build_parser().parse_args(argv[1:])
    assert args.policy == "outputs/recipe-dr/run-cpu-small" and args.perturb == "table_color"
    assert args.set[-1] == "action.test_time_yaws_deg=[-10,10]" and args.set[0] == "data.depth_median=5"
    assert args.json.endswith("vihe-dr_table_color+denoise.json")


def test_a_bad_policy_option_stops_before_anything_runs():
    for argv in (
        ["--policy", "../x=run"],
        ["--policy", "noequals"],
        ["--policies", "nobody"],
        ["--policy", "vihe=outputs/other"],  # would pose as the shipped VIHE's reports
        ["--policies", "vihe", "--set", "data.depth_median=5"],  # a variant has its own name
    ):
        with pytest.raises(SystemExit) as stop:
            main(["--conditions", "none", *argv])
        assert "--polic" in str(stop.value) or "--set" in str(stop.value)
