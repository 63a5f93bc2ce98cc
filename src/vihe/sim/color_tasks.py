"""Three ManiSkill3 tasks where the instruction decides which cube: four cubes of one size and
four colors (:data:`vihe.sim.variations.CUBE_COLORS`), the variation of the episode (from its
seed, :func:`~vihe.sim.variations.variation_of_seed`) names the one to act on.

* ``PickColorCube-v1`` (PickCube): pick up the named cube and move it to the green target;
* ``PushColorCube-v1`` (PushCube): push the named cube onto the striped target strip that lies in
  front of the whole row of cubes;
* ``StackColorCube-v1`` (StackCube): stack one named cube on another (12 ordered pairs).

Each subclasses ManiSkill's own task and points its attributes (``cube``; ``obj``; ``cubeA`` and
``cubeB``) at the chosen cubes, so the task's success check and ManiSkill's motion-planning
solution act on the chosen cube only. Cube positions come from
:func:`~vihe.sim.variations.sample_layout`: no overlaps, every cube's path clear of the others, and
the same scene whichever cube the variation names (seeds ``4k .. 4k + 3`` share it), so nothing but
the instruction says which cube is meant. The scenes hold one environment (``num_envs=1``, as vihe
runs them).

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

from vihe.sim.variations import (
    CUBE_COLORS,
    CUBE_HALF_SIZE,
    PICK_COLOR_CUBE,
    PUSH_COLOR_CUBE,
    PUSH_GOAL_RADIUS,
    PUSH_STRIP_HALF_LENGTH,
    STACK_COLOR_CUBE,
    Layout,
    Variation,
    push_goal,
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
        layout = sample_layout(self.task_id, seed)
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


class GoalPoint:
    """Where PushColorCube's named cube must go, held as a pose without a body.

    PushCube's success check, observation and ManiSkill's expert read ``goal_region.pose``; a marker
    there would point at the named cube, so the scene shows the target strip instead and this
    point (on the strip, ahead of the named cube) has nothing to render."""

    def __init__(self, pose: Pose) -> None:
        self.pose = pose

    def set_pose(self, pose: Pose) -> None:
        self.pose = pose


TARGET_RED = (194 / 255, 19 / 255, 22 / 255, 1.0)
"""ManiSkill's red of its red-and-white push target."""


@register_env("PushColorCube-v1", max_episode_steps=50)
class PushColorCubeEnv(ColorCubes, PushCubeEnv):
    """PushCube with four colored cubes in a row and a red-and-white striped target strip in front of
    all of them; the named one (``self.obj``) is pushed straight onto the strip (``goal_region``:
    the point on it ahead of the named cube, :class:`GoalPoint`)."""

    task_id = "PushColorCube-v1"
    variations = PUSH_COLOR_CUBE

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self._build_cubes()
        builder = self.scene.create_actor_builder()
        stripes = 5  # red, white, red, white, red across the strip's width (x), as PushCube's rings
        width = 2 * PUSH_GOAL_RADIUS / stripes
        for i in range(stripes):
            builder.add_box_visual(
                pose=sapien.Pose(p=[-PUSH_GOAL_RADIUS + (i + 0.5) * width, 0.0, 0.0]),
                half_size=[width / 2, PUSH_STRIP_HALF_LENGTH, 5e-6],
                material=sapien.render.RenderMaterial(base_color=list(TARGET_RED if i % 2 == 0 else (1, 1, 1, 1))),
            )
        builder.initial_pose = sapien.Pose(p=[0.0, 0.0, 1e-3])
        self.target_strip = builder.build_kinematic(name="target_strip")
        self.goal_region = GoalPoint(Pose.create_from_pq(p=self._tensor([0.0, 0.0, 1e-3])))

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        (self.obj,) = self._choose()
        super()._initialize_episode(env_idx, options)
        layout = self._place_cubes()
        named = list(self.cubes.values()).index(self.obj)
        self.target_strip.set_pose(Pose.create_from_pq(p=self._tensor(layout.goal + (0.0, 0.0, 1e-3))))
        self.goal_region.set_pose(Pose.create_from_pq(p=self._tensor(push_goal(layout, named) + (0.0, 0.0, 1e-3))))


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
