"""The environment interface on ManiSkill3: one task of :func:`vihe.sim.maniskill.make_env`, moved
between keyposes by :class:`vihe.sim.executor.KeyposeExecutor`."""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path

import numpy as np

from vihe.data.observation import Observation
from vihe.policies.base import Action, EpisodeContext
from vihe.sim.env_base import EnvBase, MoveResult
from vihe.sim.maniskill import FIXED_CAMERAS, make_env, sensors_off, task_spec, to_observation
from vihe.sim.perturb import EpisodePerturbation, Perturbation, draw_episode
from vihe.sim.perturb_maniskill import check_task_perturbations, place_distractors
from vihe.sim.variations import check_instruction_mode, episode_instruction

VIDEO_SIZE = 256
"""Side of the render camera's frames in episode videos (pixels)."""


class VideoRecorder:
    """Frames of the env's render camera every ``every`` control steps, saved as mp4 (imageio,
    which ManiSkill brings) or, without it, as an animated GIF."""

    def __init__(self, env, every: int = 2) -> None:
        self.env, self.every, self.frames, self.count = env, every, [], 0

    def __call__(self) -> None:
        self.count += 1
        if self.count % self.every == 0:
            image = self.env.render()
            image = image[0] if getattr(image, "ndim", 3) == 4 else image
            self.frames.append(np.asarray(image.cpu() if hasattr(image, "cpu") else image, dtype=np.uint8))

    def save(self, path) -> str:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not self.frames:
            return ""
        try:
            import imageio.v2 as imageio

            out = path.with_suffix(".mp4")
            imageio.mimwrite(out, self.frames, fps=20)
        except Exception:  # noqa: BLE001 - no ffmpeg backend: fall back to a GIF
            from PIL import Image

            out = path.with_suffix(".gif")
            images = [Image.fromarray(f) for f in self.frames]
            images[0].save(out, save_all=True, append_images=images[1:], duration=50, loop=0)
        self.frames, self.count = [], 0
        return str(out)


class ManiSkillEnv(EnvBase):
    """A ManiSkill task with vihe's camera rig (:func:`~vihe.sim.maniskill.make_env`), its moves
    made by the keypose executor with the task's settings (:class:`~vihe.sim.maniskill.TaskSpec`).

    Args:
        task: a name of :data:`vihe.sim.maniskill.SUITE`.
        image_size: the observation cameras' resolution.
        video: record the executor's moves (:meth:`save_video`).
        perturbations: what every episode perturbs (:mod:`vihe.sim.perturb`), its values drawn
            from the episode's seed; none by default.
    """

    rollout_exceptions = (RuntimeError,)
    """SAPIEN's and PhysX's C++ errors reach Python as ``RuntimeError`` (pybind11), and so do
    mplib's: its RRT plans are time-parameterised inside ``plan_qpos_to_pose``, which raises
    ``RuntimeError("Fail to parameterize path")`` when TOPP-RA finds no profile (the executor
    catches that only on its own paths); ManiSkill's motion-planning experts (the oracle runs them
    at the start of an episode) fail the same way. A policy's own ``RuntimeError`` (a torch
    error) is not one of these: the runner never guards a plain policy's calls with them."""

    def __init__(
        self, task: str, image_size: int = 128, video: bool = False, perturbations: tuple[Perturbation, ...] = ()
    ) -> None:
        from vihe.sim.executor import KeyposeExecutor

        self.task, self.spec = task, task_spec(task)
        render = {"width": VIDEO_SIZE, "height": VIDEO_SIZE}
        extra = {"render_mode": "rgb_array", "human_render_camera_configs": render} if video else {}
        self.env = make_env(task, image_size=image_size, **extra)
        self.executor = KeyposeExecutor(
            self.env,
            direct_move=self.spec.direct_move,
            speed=self.spec.joint_speed,
            closing_command=self.spec.closing_command,
        )
        self.recorder = VideoRecorder(self.env) if video else None
        self.executor.on_step = self.recorder  # frames only while the executor moves the arm
        self._rebuilt_for: int | None = None  # the seed whose episode started with a rebuilt scene
        self._seed: int | None = None  # the episode's
        self.perturbations: tuple[Perturbation, ...] = ()
        self.perturbation: EpisodePerturbation | None = None  # the episode's drawn values
        self.set_perturbations(perturbations)

    @classmethod
    def check_task(cls, task: str) -> None:
        task_spec(task)

    @classmethod
    def check_instructions(cls, task: str, mode: str) -> None:
        check_instruction_mode(task_spec(task).task_variations, mode, task)

    @classmethod
    def check_perturbations(cls, task: str, perturbations: tuple[Perturbation, ...]) -> None:
        check_task_perturbations(task, task_spec(task), tuple(perturbations))

    def set_perturbations(self, perturbations: tuple[Perturbation, ...]) -> None:
        self.check_perturbations(self.task, perturbations)
        self.perturbations = tuple(perturbations)

    def perturbation_record(self) -> dict:
        return self.perturbation.record() if self.perturbation is not None else {}

    def _build_perturbed(self, seed: int) -> None:
        """Draw the perturbation of the episode of ``seed``; the next reconfiguring reset builds it."""
        self.perturbation = draw_episode(self.perturbations, seed, tuple(FIXED_CAMERAS)) if self.perturbations else None
        self.env.unwrapped.vihe_perturbation = self.perturbation

    def _after_reset(self) -> None:
        if self.perturbation is not None and self.perturbation.distractors is not None:
            place_distractors(self.env, self.perturbation)

    @property
    def variation(self) -> int:
        """The variation number of the episode (a function of its seed, see :mod:`vihe.sim.variations`)."""
        return self.spec.variation_of(self._episode_seed())

    @property
    def instruction(self) -> str:
        return self.spec.task_variations[self.variation].instruction

    def episode_instruction(self, mode: str = "own") -> str:
        return episode_instruction(self.spec.task_variations, self._episode_seed(), mode)

    def _episode_seed(self) -> int:
        if self._seed is None:
            raise RuntimeError(f"{self.task}: no episode yet (reset(seed) first)")
        return self._seed

    def reset(self, seed: int, observe: bool = True) -> None:
        # An episode starts from a rebuilt scene (once: a privileged policy's episode_context
        # did it already, before the expert ran): PhysX keeps contact and solver state across
        # plain resets, and an episode's moves then differ by tenths of a millimetre with the
        # episodes run before it. Rebuilt, an episode depends on its seed only, and worker
        # processes give the serial records.
        options = {} if self._rebuilt_for == seed else {"reconfigure": True}
        if options:
            self._build_perturbed(seed)
        with nullcontext() if observe else sensors_off(self.env):
            self.env.reset(seed=seed, options=options)
        self._after_reset()
        self._rebuilt_for, self._seed = None, seed
        self.executor.reset()

    def observe(self) -> Observation:
        obs = self.env.unwrapped.get_obs(unflattened=True)
        observation = to_observation(obs, self.env, self.executor.gripper > 0)
        if self.perturbation is not None and self.perturbation.depth_noise is not None:
            for view in observation.cameras.values():
                view.depth = self.perturbation.noisy_depth(view.depth)
        return observation

    def execute(self, action: Action) -> MoveResult:
        with sensors_off(self.env):  # no rendering while the arm moves
            return self.executor.execute(action.pose, action.gripper_open, action.collision_avoidance)

    def settle(self) -> bool:
        with sensors_off(self.env):
            return self.executor.wait_for_success()

    def success(self) -> bool:
        return self.executor.success()

    def task_metrics(self) -> dict[str, float | list[float]]:
        return self.executor.task_metrics()

    def episode_context(self, seed: int) -> EpisodeContext:
        self._build_perturbed(seed)
        with sensors_off(self.env):  # the episode starts here, from a rebuilt scene (see reset)
            self.env.reset(seed=seed, options={"reconfigure": True})
        self._after_reset()  # the expert sees the distractors too
        self._rebuilt_for = seed
        # The oracle runs ManiSkill's expert on the gym env and reads the executor's gripper.
        return EpisodeContext(self.env, self.executor, self.task, seed)

    def save_video(self, path) -> str:
        return self.recorder.save(path) if self.recorder is not None else ""

    def close(self) -> None:
        self.env.close()
