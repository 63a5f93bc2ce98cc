"""The study's protocol: which tasks each condition runs on, and the command it runs."""

from __future__ import annotations

from experiments.robustness.study import CONDITIONS, TASKS, command, condition_tasks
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
