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

from experiments.robustness.study import MAX_KEYFRAME_STEPS, POLICIES, RESULTS, result_path, split_condition
from vihe.geometry.se3 import quat_angle

DOCS = Path(__file__).resolve().parents[2] / "docs"
DEPART_M, DEPART_DEG = 0.02, 10.0


def flipped_episode(policy: str, condition: str, task: str | None = None) -> tuple[str, int]:
    """The first (task, seed) solved in the study's unperturbed run and failed under ``condition``
    by the policy (not by a simulator error); only of ``task``, if given."""
    plain = json.loads(result_path(policy, "none").read_text())["tasks"]
    perturbed = json.loads(result_path(policy, condition).read_text())["tasks"]
    for name, report in perturbed.items():
        if task is not None and name != task:
            continue
        solved = {r["seed"] for r in plain[name]["records"] if r["success"]}
        for record in report["records"]:
            if not record["success"] and "error" not in record and record["seed"] in solved:
                return name, record["seed"]
    raise SystemExit(f"{condition}: no episode solved unperturbed and failed perturbed by the policy")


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
    from vihe.sim.runner import task_perturbations

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--condition", required=True)
    parser.add_argument("--policy", default="vihe", choices=list(POLICIES))
    parser.add_argument("--task")
    parser.add_argument("--seed", type=int, help="with --task: this episode (default: the study's first flipped one)")
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    if args.seed is not None and args.task is None:
        parser.error("--seed needs --task")
    task, seed = (
        (args.task, args.seed) if args.seed is not None else flipped_episode(args.policy, args.condition, args.task)
    )
    factor, acting = split_condition(args.condition)  # a variant: the policy acts with its overrides
    _, per_task = task_perturbations(ManiSkillEnv, [task], () if factor == "none" else factor)  # 'all': what it takes
    policy = make_policy(POLICIES[args.policy], device="cpu", overrides=list(acting))
    envs = {}
    try:
        for name, perturbations in (("plain", ()), ("perturbed", per_task[task])):
            env = ManiSkillEnv(task, image_size=128)
            envs[name] = env
            env.set_perturbations(perturbations)
            env.reset(seed)
        instruction = envs["plain"].episode_instruction()
        departed = None
        for step in range(MAX_KEYFRAME_STEPS):  # the runner's episode: a decision, a move, success ends it
            sheets = {
                name: observation_sheet(policy, env.observe(), instruction, step, label=f"{name}, decision {step}")
                for name, env in envs.items()
            }
            actions = {name: s.prediction.action for name, s in sheets.items()}
            if departs(actions["plain"], actions["perturbed"]):
                departed = step
                break
            for name, env in envs.items():
                env.execute(actions[name])
            if envs["plain"].success() or envs["perturbed"].success():
                break
        if departed is None:
            raise SystemExit(
                f"{task} seed {seed} under {args.condition}: no decision departs (> {DEPART_M * 100:.0f} cm, "
                f"> {DEPART_DEG:.0f} deg or the gripper) before the episode ends; the failure is in execution"
            )
        record = envs["perturbed"].perturbation_record()
    except envs.get("plain", ManiSkillEnv).rollout_exceptions as exc:
        raise SystemExit(f"{task} seed {seed}: the simulator failed ({type(exc).__name__}: {exc})") from exc
    finally:
        for env in envs.values():
            env.close()
    out = Path(args.out) if args.out else DOCS / f"robustness_{args.condition}.png"
    top, bottom = (np.asarray(sheets[n].image.convert("RGB")) for n in ("plain", "perturbed"))
    width = max(top.shape[1], bottom.shape[1])
    pad = [np.pad(im, ((0, 8), (0, width - im.shape[1]), (0, 0)), constant_values=255) for im in (top, bottom)]
    from benchmarks.common import write_json
    from vihe.io import atomic_open

    with atomic_open(out) as handle:
        Image.fromarray(np.concatenate(pad, 0)).save(handle, format="PNG")
    a, b = actions["plain"], actions["perturbed"]
    summary = {
        "policy": args.policy,
        "condition": args.condition,
        "task": task,
        "seed": seed,
        "decision": departed,
        "picture": out.name,
        "plain": {"position": np.round(a.position, 4).tolist(), "gripper_open": a.gripper_open},
        "perturbed": {"position": np.round(b.position, 4).tolist(), "gripper_open": b.gripper_open},
        "distance_cm": round(float(np.linalg.norm(np.asarray(a.position) - np.asarray(b.position))) * 100, 2),
        "turn_deg": round(
            float(torch.rad2deg(quat_angle(torch.as_tensor(a.quaternion), torch.as_tensor(b.quaternion)))), 1
        ),
        "perturbation": record,
    }
    write_json(RESULTS / f"failure_sheet_{args.policy}_{args.condition}.json", summary)
    print(json.dumps(summary))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
