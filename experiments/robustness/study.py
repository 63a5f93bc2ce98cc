"""The perturbation study: the shipped VIHE and RVT under each ``--perturb`` factor, and under ``all``.

Runs ``vihe sim eval`` once per (policy, condition), on the tasks of :data:`TASKS` that take the
condition's factor, 25 seeds from :data:`SEED`, and writes each report to
``results/<policy>_<condition>.json`` (a condition already there is skipped, so a stopped study goes
on where it stopped; one that another policy source, seed or ``--set`` wrote stops it, exit 2).
Conditions go in :data:`CONDITIONS` order, the two policies one after the other for each, so a
partial study compares them on the same conditions.

    .venv/bin/python -m experiments.robustness.study [--conditions none,depth_noise+outliers] [--policies vihe]

A policy besides the shipped two (a training run, a checkpoint) joins with ``--policy NAME=SOURCE``
and its acting settings with ``--set KEY=VALUE`` (for every run of that call); its reports are
``results/NAME_<condition>.json`` like theirs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchmarks.common import add_study_policy_arguments, run_missing_evaluations, study_policies
from vihe.errors import ConfigError
from vihe.sim.maniskill_env import ManiSkillEnv
from vihe.sim.perturb import FACTORS, Perturbation

RESULTS = Path(__file__).resolve().parent / "results"
TASKS = ("PickCube-v1", "StackCube-v1", "PushCube-v1", "PlaceSphere-v1")
"""Chosen before any perturbed run: the four pick/push/place tasks both shipped policies solve
(>= 0.72 unperturbed at seed 100000); between them they take every factor (receivers: StackCube's
cube B, PushCube's goal, PlaceSphere's bin; ``object_size``: PickCube and PushCube)."""
SEED = 300000
"""First seed of every condition: seeds no policy or setting was chosen on."""
EPISODES = 25
MAX_KEYFRAME_STEPS = 15
"""As the shipped policies' own evaluation (``benchmarks/results/shipped_eval_*.json``)."""
CONDITIONS = ("none", *FACTORS, "all")
POLICIES = {"vihe": "pretrained", "rvt": "pretrained:rvt"}
VARIANTS = {
    "outliers": ("data.outlier_voxel=0.01", "data.outlier_min_points=8"),
    "denoise": ("data.depth_median=5", "data.outlier_voxel=0.01", "data.outlier_min_points=8"),
}
"""Acting changes a condition may run with (``CONDITION+VARIANT``): ``outliers`` drops the cloud's
isolated points (:func:`vihe.data.pointcloud.dense_points`; 1 cm voxels, 8 points); ``denoise``
first median-filters each depth image over 5 x 5 pixels. Chosen with ``depth_probe.py`` on
training seeds 0-1 of PickCube and StackCube (not the study's seeds)."""


def split_condition(name: str) -> tuple[str, tuple[str, ...]]:
    """``"depth_noise+outliers"`` -> ``("depth_noise", (acting overrides of the variant))``."""
    condition, _, variant = name.partition("+")
    if variant and variant not in VARIANTS:
        raise SystemExit(f"variant {variant!r}: expected one of {', '.join(VARIANTS)}")
    return condition, VARIANTS.get(variant, ())


def condition_tasks(condition: str) -> list[str]:
    """The tasks of :data:`TASKS` that take ``condition`` (every task for ``none`` and ``all``)."""
    condition, _ = split_condition(condition)
    if condition not in CONDITIONS:
        raise SystemExit(f"condition {condition!r}: expected one of {', '.join(CONDITIONS)}")
    if condition in ("none", "all"):
        return list(TASKS)
    kept = []
    for task in TASKS:
        try:
            ManiSkillEnv.check_perturbations(task, (Perturbation(condition),))
        except ConfigError:  # the task cannot take the factor
            pass
        else:
            kept.append(task)
    return kept


def result_path(policy: str, condition: str) -> Path:
    return RESULTS / f"{policy}_{condition}.json"


def command(
    policy: str, condition: str, workers: int, policies: dict | None = None, extra_acting: tuple[str, ...] = ()
) -> list[str]:
    cmd = [
        str(Path(sys.executable).parent / "vihe"), "sim", "eval",
        "--policy", (policies or POLICIES)[policy],
        "--tasks", ",".join(condition_tasks(condition)),
        "--episodes", str(EPISODES), "--seed", str(SEED),
        "--max-keyframe-steps", str(MAX_KEYFRAME_STEPS),
        "--workers", str(workers),
        "--json", str(result_path(policy, condition)),
    ]  # fmt: skip
    factor, acting = split_condition(condition)
    if factor != "none":
        cmd += ["--perturb", factor]
    for item in (*acting, *extra_acting):
        cmd += ["--set", item]
    return cmd


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--conditions", default=",".join(CONDITIONS))
    add_study_policy_arguments(parser, POLICIES)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    known, policies = study_policies(args, POLICIES)
    conditions = args.conditions.split(",")
    for condition in conditions:
        condition_tasks(condition)  # an unknown name fails before anything runs
    RESULTS.mkdir(parents=True, exist_ok=True)
    runs = [
        (command(p, c, args.workers, known, tuple(args.set)), result_path(p, c)) for c in conditions for p in policies
    ]
    run_missing_evaluations(runs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
