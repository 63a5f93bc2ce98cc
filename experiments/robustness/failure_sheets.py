"""Why a perturbation breaks an episode: the policy's stage pictures where the perturbed episode first departs.

For a (condition, task, seed) the study recorded as solved unperturbed and failed perturbed, runs
the policy through both episodes side by side (same seed, same initial scene) and, at the first
decision whose answer departs from the plain episode's (> 2 cm, > 10° or another gripper state),
draws both decisions' stages (every view with its heatmap and the predicted point) one above the
other into ``docs/robustness_<condition>.png``. Without ``--task/--seed`` it takes the study's first
such episode of the condition.

    .venv/bin/python -m experiments.robustness.failure_sheets --condition distractors [--policy vihe]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from experiments.robustness.study import MAX_KEYFRAME_STEPS, POLICIES, result_path
from vihe.geometry.se3 import quat_angle

DOCS = Path(__file__).resolve().parents[2] / "docs"
DEPART_M, DEPART_DEG = 0.02, 10.0


def flipped_episode(policy: str, condition: str) -> tuple[str, int]:
    """The first (task, seed) solved in the study's unperturbed run and failed under ``condition``."""
    plain = json.loads(result_path(policy, "none").read_text())["tasks"]
    perturbed = json.loads(result_path(policy, condition).read_text())["tasks"]
    for task, report in perturbed.items():
        solved = {r["seed"] for r in plain[task]["records"] if r["success"]}
        for record in report["records"]:
            if not record["success"] and record["seed"] in solved:
                return task, record["seed"]
    raise SystemExit(f"{condition}: no episode solved unperturbed and failed perturbed")


def departs(a, b) -> bool:
    """Whether action ``b`` departs from ``a``: > 2 cm, > 10° or another gripper state."""
    angle = float(torch.rad2deg(quat_angle(torch.as_tensor(a.quaternion), torch.as_tensor(b.quaternion))))
    far = np.linalg.norm(np.asarray(a.position) - np.asarray(b.position)) > DEPART_M
    return bool(far or angle > DEPART_DEG or a.gripper_open != b.gripper_open)


def main(argv: list[str] | None = None) -> int:
    from PIL import Image

    from vihe.evaluation.prediction_sheet import observation_sheet
    from vihe.policies.factory import make_policy
    from vihe.sim.maniskill_env import ManiSkillEnv
    from vihe.sim.perturb import parse_perturbations

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--condition", required=True)
    parser.add_argument("--policy", default="vihe", choices=list(POLICIES))
    parser.add_argument("--task")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    task, seed = (args.task, args.seed) if args.task else flipped_episode(args.policy, args.condition)
    policy = make_policy(POLICIES[args.policy], device="cpu")
    envs = {}
    for name, perturb in (("plain", None), ("perturbed", args.condition)):
        env = ManiSkillEnv(task, image_size=128)
        env.set_perturbations(parse_perturbations(None if perturb is None else perturb))
        env.reset(seed)
        envs[name] = env
    instruction = envs["plain"].episode_instruction()
    for step in range(MAX_KEYFRAME_STEPS):
        sheets = {
            name: observation_sheet(policy, env.observe(), instruction, step, label=f"{name}, decision {step}")
            for name, env in envs.items()
        }
        actions = {name: s.prediction.action for name, s in sheets.items()}
        if departs(actions["plain"], actions["perturbed"]) or step == MAX_KEYFRAME_STEPS - 1:
            break
        for name, env in envs.items():
            env.execute(actions[name])
    out = Path(args.out) if args.out else DOCS / f"robustness_{args.condition}.png"
    top, bottom = (np.asarray(sheets[n].image.convert("RGB")) for n in ("plain", "perturbed"))
    width = max(top.shape[1], bottom.shape[1])
    pad = [np.pad(im, ((0, 8), (0, width - im.shape[1]), (0, 0)), constant_values=255) for im in (top, bottom)]
    from vihe.io import atomic_open

    with atomic_open(out) as handle:
        Image.fromarray(np.concatenate(pad, 0)).save(handle, format="PNG")
    a, b = actions["plain"], actions["perturbed"]
    print(
        json.dumps(
            {
                "policy": args.policy,
                "condition": args.condition,
                "task": task,
                "seed": seed,
                "decision": step,
                "plain": {"position": np.round(a.position, 4).tolist(), "gripper_open": a.gripper_open},
                "perturbed": {"position": np.round(b.position, 4).tolist(), "gripper_open": b.gripper_open},
                "perturbation": envs["perturbed"].perturbation_record(),
            }
        )
    )
    print(f"wrote {out}")
    for env in envs.values():
        env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
