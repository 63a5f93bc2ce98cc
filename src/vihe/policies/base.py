"""The policy interface every ``vihe`` policy implements (VIHE, the RVT baseline, the oracle,
later a policy server's client), and the types it speaks: an :class:`Action` per keyframe.

A runner calls ``reset()`` at the start of an episode, then ``select_action(observation,
instruction)`` once per keyframe decision; ``predict`` returns the same action with the
policy's own detail (VIHE: each stage's pose, views and heatmaps). A
:class:`PrivilegedPolicy` (the oracle) also reads the simulator: the runner hands it the
episode's :class:`EpisodeContext` first.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from vihe.data.observation import Observation


@dataclass
class Action:
    """One keyframe decision: gripper pose (xyz + xyzw), gripper open, use collision avoidance."""

    pose: np.ndarray
    gripper_open: bool
    collision_avoidance: bool

    @property
    def position(self) -> np.ndarray:
        return self.pose[:3]

    @property
    def quaternion(self) -> np.ndarray:
        return self.pose[3:]


@runtime_checkable
class Policy(Protocol):
    """What a runner needs from a policy."""

    def reset(self) -> None:
        """Forget the current episode (the count of decisions made, any cached state)."""

    def select_action(self, observation: Observation, instruction: str) -> Action:
        """The next keyframe action; counts as one decision of the episode."""

    def predict(self, observation: Observation, instruction: str, step: int | None = None) -> Any:
        """The next action with the policy's own detail (``.action`` is the :class:`Action`);
        ``step``: decisions made so far in this episode (default: the policy's own count)."""


@dataclass
class EpisodeContext:
    """What a privileged policy may read when an episode starts: the simulator itself."""

    env: Any
    executor: Any
    task: str
    seed: int


@runtime_checkable
class PrivilegedPolicy(Policy, Protocol):
    """A policy that reads the simulator's state, not only observations (the oracle).

    ``begin_episode`` comes before ``reset`` and returns fields for the episode's record; an
    ``expert_success`` of False there means the seed cannot be scored and does not count. With
    ``observes`` False the runner renders nothing and passes ``observation=None``.
    ``select_action`` may return ``None``: nothing more to do (the runner lets the scene settle
    and scores it). ``episode_info()`` adds fields to the record when the episode ends.
    """

    observes: bool

    def begin_episode(self, context: EpisodeContext) -> dict: ...

    def episode_info(self) -> dict: ...


@runtime_checkable
class SavablePolicy(Policy, Protocol):
    """A policy with weights: written to a folder and read back from one."""

    def save_pretrained(self, directory: str | Path) -> None: ...

    @classmethod
    def from_pretrained(cls, path: str | Path, device=None, overrides: list[str] | None = None) -> SavablePolicy: ...
