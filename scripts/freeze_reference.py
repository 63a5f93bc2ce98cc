"""Freeze what the shipped policies answer on one stored observation, so a test can tell when
loading, preprocessing or the model changed their decisions.

    .venv/bin/python scripts/freeze_reference.py [--observation-only] [--task PickCube-v1] [--seed 100000]

Writes ``tests/fixtures/pretrained/observation`` (a one-frame native episode: the first
observation of ``--task`` at ``--seed``, rendered by ManiSkill; only when missing, so the
reference never moves under the test) and ``tests/fixtures/pretrained/reference.json`` (per
shipped policy: every stage's pose, the open and collision decisions). Rerun after reshipping.
"""

from __future__ import annotations

import argparse
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

FIXTURE = REPO / "tests" / "fixtures" / "pretrained"


def write_observation(task: str, seed: int, path: Path) -> None:
    """The first observation of ``task`` at ``seed`` as a one-frame native episode."""
    import numpy as np

    from vihe.data.recording import write_episode
    from vihe.sim.maniskill_env import ManiSkillEnv

    env = ManiSkillEnv(task, image_size=128)
    env.reset(seed)
    obs, instruction = env.observe(), env.instruction
    env.close()
    frames = {
        "gripper_pose": [obs.gripper_pose],
        "gripper_open": [obs.gripper_open],
        "gripper_joint_positions": [obs.gripper_joint_positions],
        "joint_positions": [obs.joint_positions],
        "joint_velocities": [obs.joint_velocities],
        "ignore_collisions": [0.0],
    }
    frames = {k: np.asarray(v) for k, v in frames.items()}
    write_episode(
        path,
        task=task,
        seed=seed,
        instructions=[instruction],
        frames=frames,
        keyframes=[0],
        observations={0: obs},
    )


def reference_prediction(name: str, observation, instruction: str) -> dict:
    """What shipped policy ``name`` answers: per-stage poses, open and collision decisions."""
    from vihe.policies.vihe.policy import VIHEPolicy

    policy = VIHEPolicy.from_pretrained(name, device="cpu")
    prediction = policy.predict(observation, instruction, step=0)
    return {
        "stage_poses": [p.tolist() for p in prediction.stage_poses],
        "gripper_open": prediction.action.gripper_open,
        "collision_avoidance": prediction.action.collision_avoidance,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PickCube-v1")
    parser.add_argument("--seed", type=int, default=100_000)
    parser.add_argument("--observation-only", action="store_true")
    args = parser.parse_args()
    from vihe.checkpoint import available_pretrained
    from vihe.data.native import NativeEpisode
    from vihe.io import write_json

    episode_dir = FIXTURE / "observation"
    if not episode_dir.is_dir():
        write_observation(args.task, args.seed, episode_dir)
        print(f"wrote {episode_dir}")
    if args.observation_only:
        return
    episode = NativeEpisode(episode_dir)
    observation, instruction = episode.observation(0), episode.instructions[0]
    names = [f"pretrained:{n}" for n in available_pretrained()]
    reference = {name: reference_prediction(name, observation, instruction) for name in names}
    write_json(FIXTURE / "reference.json", reference)
    print(f"wrote {FIXTURE / 'reference.json'} for {', '.join(names)}")


if __name__ == "__main__":
    main()
