"""Three ManiSkill3 tasks where the instruction decides which cube: four cubes of one size and
four colors (:data:`vihe.sim.variations.CUBE_COLORS`), the variation of the episode (from its
seed, :func:`~vihe.sim.variations.variation_of_seed`) names the one to act on.

* ``PickColorCube-v1`` (PickCube): pick up the named cube and move it to the green target;
* ``PushColorCube-v1`` (PushCube): push the named cube onto the target in front of it;
* ``StackColorCube-v1`` (StackCube): stack one named cube on another (12 ordered pairs).

Each subclasses ManiSkill's own task and points its attributes (``cube``; ``obj``; ``cubeA`` and
``cubeB``) at the chosen cubes, so the task's success check and ManiSkill's motion-planning
solution act on the chosen cube only. Cube positions come from
:func:`~vihe.sim.variations.sample_layout` (no overlaps, distractors off the chosen cube's path).
The scenes hold one environment (``num_envs=1``, as vihe runs them): one layout per seed.

Importing this module registers the tasks (:func:`vihe.sim.maniskill._import_maniskill` does).
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.envs.tasks import PickCubeEnv, PushCubeEnv, StackCubeEnv
from mani_skill.utils import common
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose
from transforms3d.euler import euler2quat

from vihe.sim.variations import (
    CUBE_COLORS,
    CUBE_HALF_SIZE,
    PICK_COLOR_CUBE,
    PUSH_COLOR_CUBE,
    PUSH_GOAL_RADIUS,
    STACK_COLOR_CUBE,
    Layout,
    Variation,
    sample_layout,
    variation_of_seed,
)


class ColorCubes:
    """What the three tasks share: the four cubes, the episode's variation and its layout.

    ``variation`` (int) and ``layout`` are the current episode's, set when it starts."""

    task_id: str
    variations: tuple[Variation, ...]

    def __init__(self, *args, **kwargs) -> None:
        if kwargs.get("num_envs", 1) != 1:
            raise ValueError(f"{self.task_id}: one scene per env (num_envs=1); got num_envs={kwargs['num_envs']}")
        self.variation = 0
        super().__init__(*args, **kwargs)

    def _build_cubes(self) -> None:
        self.cubes = {
            color: actors.build_cube(
                self.scene,
                half_size=CUBE_HALF_SIZE,
                color=list(rgba),
                name=f"{color}_cube",
                initial_pose=sapien.Pose(p=[1.0 + 0.1 * i, 0.0, CUBE_HALF_SIZE]),  # apart until placed
            )
            for i, (color, rgba) in enumerate(CUBE_COLORS.items())
        }

    def _choose(self) -> list:
        """Draw the episode's variation from its seed; the cubes it names, in its order."""
        seed = int(self._episode_seed[0])
        self.variation = variation_of_seed(seed, len(self.variations))
        return [self.cubes[c] for c in self.variations[self.variation].colors]

    def _place_cubes(self) -> Layout:
        seed = int(self._episode_seed[0])
        layout = sample_layout(self.task_id, self.variations[self.variation], seed)
        for (p, yaw), cube in zip(zip(layout.cubes, layout.yaws), self.cubes.values()):
            q = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])  # wxyz, about z
            cube.set_pose(Pose.create_from_pq(p=self._tensor(p), q=self._tensor(q)))
        self.layout = layout
        return layout

    def _tensor(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float32)[None], device=self.device)


@register_env("PickColorCube-v1", max_episode_steps=50)
class PickColorCubeEnv(ColorCubes, PickCubeEnv):
    """PickCube with four colored cubes; the named one (``self.cube``) goes to the green target."""

    task_id = "PickColorCube-v1"
    variations = PICK_COLOR_CUBE

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self._build_cubes()
        self.goal_site = actors.build_sphere(
            self.scene,
            radius=self.goal_thresh,
            color=[0, 1, 0, 1],
            name="goal_site",
            body_type="kinematic",
            add_collision=False,
            initial_pose=sapien.Pose(),
        )
        self._hidden_objects.append(self.goal_site)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        (self.cube,) = self._choose()
        super()._initialize_episode(env_idx, options)  # the robot and the table; the poses are redone below
        layout = self._place_cubes()
        self.goal_site.set_pose(Pose.create_from_pq(p=self._tensor(layout.goal)))


@register_env("PushColorCube-v1", max_episode_steps=50)
class PushColorCubeEnv(ColorCubes, PushCubeEnv):
    """PushCube with four colored cubes; the named one (``self.obj``) is pushed onto the target."""

    task_id = "PushColorCube-v1"
    variations = PUSH_COLOR_CUBE

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self._build_cubes()
        self.goal_region = actors.build_red_white_target(
            self.scene,
            radius=PUSH_GOAL_RADIUS,
            thickness=1e-5,
            name="goal_region",
            add_collision=False,
            body_type="kinematic",
            initial_pose=sapien.Pose(p=[0, 0, 1e-3]),
        )

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        (self.obj,) = self._choose()
        super()._initialize_episode(env_idx, options)
        layout = self._place_cubes()
        goal = layout.goal + (0.0, 0.0, 1e-3)
        self.goal_region.set_pose(
            Pose.create_from_pq(p=self._tensor(goal), q=self._tensor(euler2quat(0, np.pi / 2, 0)))
        )


@register_env("StackColorCube-v1", max_episode_steps=50)
class StackColorCubeEnv(ColorCubes, StackCubeEnv):
    """StackCube with four colored cubes; the first named (``self.cubeA``) goes on the second
    (``self.cubeB``)."""

    task_id = "StackColorCube-v1"
    variations = STACK_COLOR_CUBE

    def _load_scene(self, options: dict):
        self.cube_half_size = common.to_tensor([CUBE_HALF_SIZE] * 3, device=self.device)
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self._build_cubes()

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        self.cubeA, self.cubeB = self._choose()
        super()._initialize_episode(env_idx, options)
        self._place_cubes()


COLOR_TASKS = (PickColorCubeEnv, PushColorCubeEnv, StackColorCubeEnv)
