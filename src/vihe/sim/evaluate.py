"""Closed-loop evaluation by name: ``evaluate("pretrained", tasks, episodes)`` resolves the policy
with :func:`vihe.policies.factory.make_policy` (the oracle included) and runs it through
:class:`vihe.sim.runner.EnvRunner`, which owns the episodes."""

from __future__ import annotations

from dataclasses import dataclass

from vihe.sim.oracle import ORACLE_FRAMES, held_object_target
from vihe.sim.runner import MAX_KEYFRAME_STEPS, EnvRunner, failure_cause, failure_causes, format_table


@dataclass(frozen=True)
class PolicyByName:
    """A policy as :func:`~vihe.policies.factory.make_policy` resolves it: what a worker process
    rebuilds its own copy from (``PolicyByName(...)()`` loads it)."""

    name: str
    device: str | None = None
    overrides: tuple[str, ...] = ()
    oracle_frame: str = "object"
    token: str | None = None

    def __call__(self):
        from vihe.policies.factory import make_policy

        overrides = list(self.overrides)
        return make_policy(
            self.name, device=self.device, overrides=overrides, oracle_frame=self.oracle_frame, token=self.token
        )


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
    workers: int = 1,
    instructions: str = "own",
    perturb: str | tuple = (),
) -> dict:
    """``policy``: a name :func:`~vihe.policies.factory.make_policy` resolves (``oracle``, a run or
    checkpoint folder, ``pretrained[:name]``) or a policy object (then ``workers`` must be 1).
    ``overrides``: config changes for acting (e.g. ``inference_stages=1``); ``oracle_frame``: one
    of :data:`ORACLE_FRAMES`; ``token``: a policy server's (``policy="ws://..."``); ``workers``:
    processes running episodes at once, each loading its own copy of the policy; ``instructions``:
    what each episode is told (:class:`EnvRunner`'s, ``own`` by default); ``perturb``: what every
    episode perturbs (``"camera_pose,depth_noise:heavy"``, ``"all"``; :mod:`vihe.sim.perturb`). Returns
    :meth:`EnvRunner.run`'s report, with the settings it ran under."""
    runner = EnvRunner(
        tasks,
        episodes,
        seed,
        image_size,
        max_keyframe_steps,
        video_dir,
        progress,
        workers=workers,
        instructions=instructions,
        perturb=perturb,
    )
    if isinstance(policy, str):
        name = policy
        build = PolicyByName(policy, device, tuple(overrides or ()), oracle_frame, token)
        # One process: the policy is loaded here first, so that a bad name fails before any env starts.
        report = runner.run(build(), name=name) if workers == 1 else runner.run(build_policy=build, name=name)
    else:
        name = None
        report = runner.run(policy)
    report["overrides"] = list(overrides or [])
    if name is not None and name != "oracle" and not name.startswith(("ws://", "wss://")):
        from vihe.checkpoint import policy_digest

        report["policy_sha256"] = policy_digest(name)  # which weights, whatever the name
    if name == "oracle":
        report["oracle_frame"] = oracle_frame
    return report


__all__ = [
    "MAX_KEYFRAME_STEPS",
    "ORACLE_FRAMES",
    "PolicyByName",
    "evaluate",
    "failure_cause",
    "failure_causes",
    "format_table",
    "held_object_target",
]
