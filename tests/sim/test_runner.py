"""The env runner's own logic on the NumPy point-reach env (no simulator needed): records, the
rollout exceptions the env declares against a policy's bugs, worker processes."""

from __future__ import annotations

import re
from typing import ClassVar

import numpy as np
import pytest

from vihe.errors import ConfigError
from vihe.policies.base import Action
from vihe.sim.reach import REACH_WORKSPACE, PointReachEnv
from vihe.sim.runner import EnvRunner

TASK = "PointReach-v0"


def goal_of(instruction: str) -> np.ndarray:
    return np.array([float(v) for v in re.search(r"\(([^)]*)\)", instruction).group(1).split(",")])


class ReachGoal:
    """Reads the goal from the instruction and goes there in one keypose, closing the gripper."""

    def reset(self):
        pass

    def select_action(self, observation, instruction):
        return Action(np.concatenate([goal_of(instruction), [0, 0, 0, 1]]), False, False)


class NaNOnSecondEpisode(ReachGoal):
    """A network that blew up on its second episode: a NaN pose, which the env cannot integrate."""

    def __init__(self):
        self.episode = 0

    def reset(self):
        self.episode += 1

    def select_action(self, observation, instruction):
        action = super().select_action(observation, instruction)
        if self.episode == 2:
            action.pose[:3] = np.nan
        return action


class Raising(ReachGoal):
    def __init__(self, error: Exception):
        self.error = error

    def select_action(self, observation, instruction):
        raise self.error


TIMING = ("seconds", "planning_ms")


def records_without_timing(report: dict) -> dict:
    return {
        t: [{k: v for k, v in r.items() if k not in TIMING} for r in e["records"]] for t, e in report["tasks"].items()
    }


def runner(episodes: int, **kwargs) -> EnvRunner:
    return EnvRunner([TASK], episodes, seed=3, progress=False, env_class=PointReachEnv, **kwargs)


def test_a_policy_that_reaches_succeeds_and_one_that_stands_still_times_out():
    task = runner(3).run(ReachGoal())["tasks"][TASK]
    assert (task["success"], task["episodes"], task["errors"], task["timeouts"]) == (1.0, 3, 0, 0)
    assert [r["seed"] for r in task["records"]] == [3, 4, 5]
    for r in task["records"]:
        env = PointReachEnv()
        env.reset(r["seed"])
        (entry,) = r["keyposes"]  # one decision, what was asked and how it went
        np.testing.assert_allclose(entry["pose"][:3], env.goal, atol=1e-4)
        assert entry["status"] == "ok" and entry["task_metrics"]["success"] == 1.0 and r["keyframe_steps"] == 1

    class StandStill(ReachGoal):
        def select_action(self, observation, instruction):
            return Action(observation.gripper_pose, True, False)

    task = runner(2, max_keyframe_steps=3).run(StandStill())["tasks"][TASK]
    assert (task["success"], task["timeouts"], task["failure_causes"]) == (0.0, 2, {"timeout": 2})
    assert all(r["keyframe_steps"] == 3 for r in task["records"])

    class OutOfReach(ReachGoal):  # an unreachable keypose is a move's status, not an error
        def select_action(self, observation, instruction):
            return Action(np.concatenate([REACH_WORKSPACE[1] + 1.0, [0, 0, 0, 1]]), False, False)

    task = runner(1, max_keyframe_steps=2).run(OutOfReach())["tasks"][TASK]
    assert task["records"][0]["failed_moves"] == ["ik_failed", "ik_failed"] and task["errors"] == 0


def test_a_rollout_exception_fails_its_episode_and_the_run_goes_on():
    task = runner(3).run(NaNOnSecondEpisode())["tasks"][TASK]
    first, second, third = task["records"]
    assert first["success"] and third["success"] and not second["success"]
    assert second["error"].startswith("FloatingPointError: PointReach: non-finite target")
    assert (task["success"], task["episodes"], task["errors"], task["failure_causes"]) == (2 / 3, 3, 1, {"error": 1})


@pytest.mark.parametrize("error", [ValueError("bad shape"), FloatingPointError("overflow in the policy")])
def test_a_policy_bug_stops_the_run_with_its_own_error(error):
    """Whatever the policy raises stops the run as itself, even a type the env declares as a
    rollout exception (FloatingPointError here, as ManiSkill's RuntimeError and torch's)."""
    with pytest.raises(type(error)) as raised:
        runner(2).run(Raising(error))
    assert raised.value is error


def test_workers_give_the_serial_records():
    serial = runner(3).run(build_policy=ReachGoal)
    parallel = runner(3, workers=2).run(build_policy=ReachGoal)
    assert records_without_timing(parallel) == records_without_timing(serial)
    assert {k: v for k, v in parallel.items() if k != "tasks"} == {k: v for k, v in serial.items() if k != "tasks"}
    assert serial["policy"] == "ReachGoal" and [r["seed"] for r in serial["tasks"][TASK]["records"]] == [3, 4, 5]
    with pytest.raises(ValueError, match="bad shape"):  # a worker's policy bug stops the run too
        runner(2, workers=2).run(build_policy=RaisesValueError)
    with pytest.raises(ConfigError, match="build_policy"):  # a policy object cannot go to other processes
        runner(2, workers=2).run(ReachGoal())
    with pytest.raises(ConfigError, match="unknown task 'Nope'"):
        EnvRunner(["Nope"], 1, env_class=PointReachEnv)


class RaisesValueError(Raising):
    def __init__(self):
        super().__init__(ValueError("bad shape"))


class SizeRecordingEnv(PointReachEnv):
    built_with: ClassVar[list[int]] = []

    def __init__(self, task: str = TASK, image_size: int = 0, video: bool = False) -> None:
        super().__init__(task, image_size, video)
        SizeRecordingEnv.built_with.append(image_size)


def test_the_cameras_resolution_reaches_every_env_and_the_report():
    SizeRecordingEnv.built_with = []
    report = EnvRunner([TASK], 2, seed=3, image_size=64, progress=False, env_class=SizeRecordingEnv).run(ReachGoal())
    assert SizeRecordingEnv.built_with and set(SizeRecordingEnv.built_with) == {64}
    assert report["image_size"] == 64
    assert runner(1).run(ReachGoal())["image_size"] == 128  # the default, as the demonstrations'
    with pytest.raises(ConfigError, match="image_size"):
        runner(1, image_size=0)
