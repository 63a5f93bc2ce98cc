"""Does a policy read the task's progress from the scene or from its time input? At the keyframe
before a StackPyramid drag (the fingers pressed on cube A, the next keypose drags A to cube B),
ask the policy for its next keypose with the time input it was trained with (decisions so far)
and with that time shifted by ``--shifts``, and sort each answer: ``drag`` (fingers shut, below
``--low`` m, more than ``--far`` m sideways from the gripper), ``open`` (the fingers open: on to
the next cube), ``stay`` (anything else: shut, near or up).

    .venv/bin/python -m experiments.time_input.time_input_probe --policy outputs/recipe-v2/run-cpu-small-d40-10000 \
        --data outputs/recipe-v2/demos/StackPyramid-v1 [--episodes 12] [--shifts -1 0 1 2] [--json OUT]

Acting is plain (``action.test_time_yaws_deg=[]``): one decision per question.
"""

from __future__ import annotations

import argparse
import math
from collections import Counter
from itertools import pairwise
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import markdown_table, write_json


def drag_keyframe(states, keyframes: list[int], low: float, far: float) -> int | None:
    """The keyframe whose next one drags: both shut and below ``low``, more than ``far`` apart."""
    for a, b in pairwise(keyframes):
        pa, pb = states[a].gripper_pose, states[b].gripper_pose
        shut = not states[a].gripper_open and not states[b].gripper_open
        if shut and pa[2] < low and pb[2] < low and math.dist(pa[:2], pb[:2]) > far:
            return a
    return None


def answer_kind(pose, gripper_open: bool, here, low: float, far: float) -> str:
    if gripper_open:
        return "open"
    return "drag" if pose[2] < low and math.dist(pose[:2], here[:2]) > far else "stay"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, help="run folder, checkpoint or pretrained[:name]")
    parser.add_argument("--data", type=Path, required=True, help="StackPyramid demonstrations")
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--shifts", type=int, nargs="+", default=[-1, 0, 1, 2])
    parser.add_argument("--low", type=float, default=0.06)
    parser.add_argument("--far", type=float, default=0.05)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    from vihe.data.episodes import find_episodes
    from vihe.data.samples import decision_step
    from vihe.policies.factory import make_policy

    policy = make_policy(args.policy, device="cpu", overrides=["action.test_time_yaws_deg=[]"])
    tally: Counter = Counter()
    rows = []
    for episode in find_episodes(args.data)[: args.episodes]:
        states, keyframes = episode.states, episode.keyframes
        at = drag_keyframe(states, keyframes, args.low, args.far)
        if at is None:
            continue
        step, _ = decision_step(keyframes, at)
        here = states[at].gripper_pose[:3]
        row = {"episode": episode.path.name, "frame": at, "time input (decisions)": step}
        for shift in args.shifts:
            prediction = policy.predict(episode.observation(at), episode.instructions[0], step=step + shift)
            kind = answer_kind(prediction.stage_poses[-1], prediction.action.gripper_open, here, args.low, args.far)
            row[f"{shift:+d}"] = kind
            tally[(shift, kind)] += 1
        rows.append(row)
        print(row, flush=True)
    summary = {f"{shift:+d}": {k: tally[(shift, k)] for k in ("drag", "stay", "open")} for shift in args.shifts}
    print(markdown_table([{"time shift": s, **c} for s, c in summary.items()], ["time shift", "drag", "stay", "open"]))
    if args.json:
        write_json(args.json, {"policy": args.policy, "data": str(args.data), "rows": rows, "summary": summary})


if __name__ == "__main__":
    main()
