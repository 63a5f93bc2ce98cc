"""The environment interface the env runner evaluates policies on (as robomimic's ``EnvBase``).

An environment is one task: ``reset(seed)``, then per keyframe decision ``observe()`` (a vihe
:class:`~vihe.data.observation.Observation`) and ``execute(action)`` (the arm's move to the
keypose, a :class:`MoveResult`), ``success()`` and ``task_metrics()`` after each move. It
declares the exceptions its simulator raises during an episode (:attr:`EnvBase.rollout_exceptions`):
the runner records those as a failed episode; any other exception stops the run.

Adapters: :class:`vihe.sim.maniskill_env.ManiSkillEnv` (ManiSkill3 with the keypose executor),
:class:`vihe.sim.reach.PointReachEnv` (NumPy only: a point gripper reaching a goal).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from vihe.data.observation import Observation
from vihe.errors import ConfigError
from vihe.policies.base import Action, EpisodeContext


@dataclass
class MoveResult:
    """How one keypose move went, as the episode's record keeps it."""

    status: str  # "ok", "ik_failed", "plan_failed"
    planning_ms: float  # IK / RRT time only, not the simulated motion
    steps: int
    position_error_mm: float
    rotation_error_deg: float


class EnvBase(ABC):
    """One task of a simulator, driven one keypose at a time.

    Constructed as ``cls(task, image_size=..., video=...)`` (worker processes build their own
    from that); :meth:`check_task` validates a task name before any simulator starts.
    """

    rollout_exceptions: tuple[type[BaseException], ...] = ()
    """What the simulator or its planner raises during an episode: a failed episode, recorded
    with its error, never the end of the run. Anything else (a policy's bug) stops the run."""

    task: str

    @classmethod
    @abstractmethod
    def check_task(cls, task: str) -> None:
        """Raise :class:`~vihe.errors.ConfigError` naming the known tasks unless ``task`` is one."""

    @property
    @abstractmethod
    def instruction(self) -> str:
        """The language instruction of the episode."""

    @property
    def variation(self) -> int:
        """The variation number of the episode just reset (0: a task with one)."""
        return 0

    @classmethod
    def check_instructions(cls, task: str, mode: str) -> None:
        """Raise :class:`~vihe.errors.ConfigError` unless the episodes of ``task`` can be given
        instructions ``mode`` (:data:`vihe.sim.variations.INSTRUCTION_MODES`). An env without
        variations has its own instruction only."""
        if mode != "own":
            raise ConfigError(
                f"instructions {mode}: {task} has no variations; only 'own' applies", param="instructions"
            )

    @classmethod
    def check_perturbations(cls, task: str, perturbations: tuple) -> None:
        """Raise :class:`~vihe.errors.ConfigError` unless the episodes of ``task`` can be perturbed by
        ``perturbations`` (:class:`vihe.sim.perturb.Perturbation`); an env without cameras or a scene takes none."""
        if perturbations:
            names = ", ".join(str(p) for p in perturbations)
            raise ConfigError(f"perturb {names}: {cls.__name__} has no perturbations", param="perturb")

    def set_perturbations(self, perturbations: tuple) -> None:
        """Perturb every episode from now on (:meth:`check_perturbations` said they apply)."""
        self.check_perturbations(self.task, perturbations)

    def perturbation_record(self) -> dict:
        """The perturbation values of the episode just reset, JSON-ready (``{}``: none)."""
        return {}

    def episode_instruction(self, mode: str = "own") -> str:
        """The instruction the episode just reset is given under ``mode`` (:meth:`check_instructions`
        said it applies); ``own`` is :attr:`instruction`."""
        return self.instruction

    @abstractmethod
    def reset(self, seed: int, observe: bool = True) -> None:
        """Start the episode of ``seed``; ``observe`` False: the policy reads no observations, so
        the env may skip rendering."""

    @abstractmethod
    def observe(self) -> Observation:
        """The cameras and the robot's state now."""

    @abstractmethod
    def execute(self, action: Action) -> MoveResult:
        """Move the gripper to ``action``'s keypose, then open or close it. A move that cannot be
        made (no IK, no plan) is a status, not an exception."""

    @abstractmethod
    def settle(self) -> bool:
        """Hold still until the scene is at rest or the task is done (the policy has nothing more
        to do); returns :meth:`success`."""

    @abstractmethod
    def success(self) -> bool:
        """Whether the task is done now."""

    @abstractmethod
    def task_metrics(self) -> dict[str, float | list[float]]:
        """The task's own evaluation of the scene now, JSON-ready (numbers, short lists)."""

    def episode_context(self, seed: int) -> EpisodeContext:
        """What a privileged policy may read at the start of the episode of ``seed``."""
        return EpisodeContext(self, None, self.task, seed)

    def save_video(self, path) -> str:
        """Write the episode's video next to ``path`` (suffix chosen by the env); returns the file
        written, ``""`` if there is none (the env records none by default)."""
        return ""

    def close(self) -> None:
        """Free the simulator."""
