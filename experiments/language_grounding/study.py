"""The language study: does a policy follow the instruction where only the instruction decides?

Runs ``vihe sim eval`` per (policy, condition) on the colour tasks (:data:`TASKS`), 25 seeds from
:data:`SEED`: ``own`` (each episode told its variation's instruction), ``shuffled`` (another
variation's: a policy that follows the words moves the wrong cube; one that ignores them scores
about 1 / variations), ``paraphrase`` (a held-out wording
of its own), and ``counterpart``: the single-object task each colour task is made from, on the same
seeds (the bar the language tasks are held to). Reports go to
``results/language_<policy>_<condition>.json``; a condition already there is skipped (one that another
policy source, seed or ``--set`` wrote stops the study, exit 2).

    .venv/bin/python -m experiments.language_grounding.study [--policies vihe,rvt] [--conditions own,shuffled]

A policy besides the shipped two (a training run, a checkpoint) joins with ``--policy NAME=SOURCE``
and its acting settings with ``--set KEY=VALUE``; its reports are ``results/language_NAME_<condition>.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchmarks.common import add_study_policy_arguments, run_missing_evaluations, study_policies

RESULTS = Path(__file__).resolve().parent / "results"
TASKS = {"PickColorCube-v1": "PickCube-v1", "PushColorCube-v1": "PushCube-v1", "StackColorCube-v1": "StackCube-v1"}
"""Each colour task and its single-object counterpart."""
SEED = 400000
"""First seed of every condition: seeds no policy or setting was chosen on."""
EPISODES = 25
MAX_KEYFRAME_STEPS = 15
CONDITIONS = ("own", "shuffled", "paraphrase", "counterpart")
POLICIES = {"vihe": "pretrained", "rvt": "pretrained:rvt"}


def result_path(policy: str, condition: str) -> Path:
    return RESULTS / f"language_{policy}_{condition}.json"


def command(
    policy: str, condition: str, workers: int, policies: dict | None = None, acting: tuple[str, ...] = ()
) -> list[str]:
    if condition not in CONDITIONS:
        raise SystemExit(f"condition {condition!r}: expected one of {', '.join(CONDITIONS)}")
    tasks = list(TASKS.values()) if condition == "counterpart" else list(TASKS)
    cmd = [
        str(Path(sys.executable).parent / "vihe"), "sim", "eval",
        "--policy", (policies or POLICIES)[policy],
        "--tasks", ",".join(tasks),
        "--episodes", str(EPISODES), "--seed", str(SEED),
        "--max-keyframe-steps", str(MAX_KEYFRAME_STEPS),
        "--workers", str(workers),
        "--json", str(result_path(policy, condition)),
    ]  # fmt: skip
    if condition != "counterpart":
        cmd += ["--instructions", condition]
    for item in acting:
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
    runs = [
        (command(p, c, args.workers, known, tuple(args.set)), result_path(p, c)) for c in conditions for p in policies
    ]
    RESULTS.mkdir(parents=True, exist_ok=True)
    run_missing_evaluations(runs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
