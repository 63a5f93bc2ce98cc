"""Closed-loop evaluation by name: ``evaluate("pretrained", tasks, episodes)`` resolves the policy
with :func:`vihe.policies.factory.make_policy` (the oracle included) and runs it through
:class:`vihe.sim.runner.ManiSkillRunner`, which owns the episodes."""

from __future__ import annotations

from vihe.sim.oracle import ORACLE_FRAMES, held_object_target
from vihe.sim.runner import MAX_KEYFRAME_STEPS, ManiSkillRunner, failure_cause, failure_causes, format_table


def evaluate(
    policy,
    tasks: list[str],
    episodes: int,
    seed: int = 0,
    image_size: int = 128,
    device: str | None = None,
    progress: bool = True,
    video_dir: str | None = None,
    max_keyframe_steps: int = MAX_KEYFRAME_STEPS,
    overrides: list[str] | None = None,
    oracle_frame: str = "object",
    token: str | None = None,
) -> dict:
    """``policy``: a name :func:`~vihe.policies.factory.make_policy` resolves (``oracle``, a run or
    checkpoint folder, ``pretrained[:name]``) or a policy object. ``overrides``: config changes for
    acting (e.g. ``inference_stages=1``); ``oracle_frame``: one of :data:`ORACLE_FRAMES`; ``token``:
    a policy server's (``policy="ws://..."``). Returns
    :meth:`ManiSkillRunner.run`'s report, with the settings it ran under."""
    runner = ManiSkillRunner(tasks, episodes, seed, image_size, max_keyframe_steps, video_dir, progress)
    name = None
    if isinstance(policy, str):
        from vihe.policies.factory import make_policy

        name = policy
        policy = make_policy(policy, device=device, overrides=overrides, oracle_frame=oracle_frame, token=token)
    report = runner.run(policy, name=name)
    report["overrides"] = list(overrides or [])
    if name == "oracle":
        report["oracle_frame"] = oracle_frame
    return report


__all__ = [
    "MAX_KEYFRAME_STEPS",
    "ORACLE_FRAMES",
    "evaluate",
    "failure_cause",
    "failure_causes",
    "format_table",
    "held_object_target",
]
