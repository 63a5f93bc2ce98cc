"""vihe's colour tasks in ManiSkill: the seed's variation decides which cube the task's attributes
(and so its success check and its expert) point at, the layout is the one drawn for the seed, and
success moves with the chosen cube only. One env per task (each test ~10 s, mostly building it).
"""

from __future__ import annotations

import numpy as np
import pytest

from vihe.sim.variations import CUBE_COLORS, episode_instruction, push_goal, sample_layout


def _env(task):
    from vihe.sim.maniskill_env import ManiSkillEnv

    return ManiSkillEnv(task, image_size=32)


def _p(actor) -> np.ndarray:
    return actor.pose.p[0].cpu().numpy()


def _move(actor, p) -> None:
    import torch
    from mani_skill.utils.structs.pose import Pose

    actor.set_pose(Pose.create_from_pq(p=torch.tensor(np.asarray(p, dtype=np.float32)[None])))


def _success(base) -> bool:
    return bool(base.evaluate()["success"].item())


def _check_scene(env, seed: int, colors: tuple[str, ...]) -> None:
    """The episode of ``seed`` has its variation, names ``colors`` and shows the seed's layout."""
    base = env.env.unwrapped
    variation = env.spec.task_variations[env.spec.variation_of(seed)]
    assert base.variation == env.variation == env.spec.variation_of(seed)
    assert variation.colors == colors and env.instruction == variation.instruction
    layout = sample_layout(env.task, seed)
    for cube, p in zip(base.cubes.values(), layout.cubes):
        np.testing.assert_allclose(_p(cube), p, atol=1e-5)
    assert [c.name for c in base.cubes.values()] == [f"{c}_cube" for c in CUBE_COLORS]


@pytest.mark.needs_sim
def test_pick_color_cube_succeeds_with_the_named_cube_at_the_target_only():
    env = _env("PickColorCube-v1")
    try:
        env.reset(2, observe=False)
        base = env.env.unwrapped
        _check_scene(env, 2, ("yellow",))
        assert base.cube is base.cubes["yellow"]
        goal = _p(base.goal_site)
        assert not _success(base)
        for color in ("red", "blue", "purple"):  # a distractor at the target is no success
            start = _p(base.cubes[color])
            _move(base.cubes[color], goal)
            assert not _success(base), color
            _move(base.cubes[color], start)
        _move(base.cubes["yellow"], goal)
        assert _success(base)
    finally:
        env.close()


@pytest.mark.needs_sim
def test_push_color_cube_succeeds_with_the_named_cube_on_the_target_and_shuffles_instructions():
    from vihe.sim.runner import EnvRunner

    env = _env("PushColorCube-v1")
    try:
        env.reset(1, observe=False)
        base = env.env.unwrapped
        _check_scene(env, 1, ("blue",))
        assert base.obj is base.cubes["blue"]
        goal = _p(base.goal_region) + (0, 0, 0.02)
        layout = sample_layout("PushColorCube-v1", 1)
        np.testing.assert_allclose(goal[:2], push_goal(layout, 1)[:2], atol=1e-5)  # on the strip, ahead of it
        np.testing.assert_allclose(goal[1], _p(base.obj)[1], atol=1e-5)
        # The strip lies across the row, the same whichever cube is named: it points at none.
        np.testing.assert_allclose(_p(base.target_strip)[:2], (layout.goal[0], 0.0), atol=1e-5)
        for color in ("red", "yellow", "purple"):
            start = _p(base.cubes[color])
            _move(base.cubes[color], goal)
            assert not _success(base), color
            _move(base.cubes[color], start)
        _move(base.obj, goal)
        assert _success(base)

        # The runner tells a policy another variation's instruction under shuffled.
        heard = []
        record = {}
        EnvRunner(["PushColorCube-v1"], 1, progress=False, instructions="shuffled").run_episode(
            env, Listener(heard), 5, record
        )
        assert heard == [record["instruction"]] == [episode_instruction(env.spec.task_variations, 5, "shuffled")]
        assert "blue" not in record["instruction"] and env.instruction == "push the blue cube to the target"
        assert record["variation"] == env.spec.variation_of(5) == 1 == env.variation  # the scene's, not the words'
    finally:
        env.close()


class Listener:
    """A policy that notes its instruction and does nothing."""

    def __init__(self, heard: list) -> None:
        self.heard = heard

    def reset(self):
        pass

    def select_action(self, observation, instruction):
        """Answers None: nothing to do, the episode ends."""
        self.heard.append(instruction)


@pytest.mark.needs_sim
def test_stack_color_cube_needs_the_named_cube_on_the_named_cube_and_records_its_variation(tmp_path):
    from vihe.data.episodes import open_episode
    from vihe.sim.generate import GenerateOptions, generate_one

    env = _env("StackColorCube-v1")
    try:
        env.reset(6, observe=False)  # variation 7: yellow on blue
        base = env.env.unwrapped
        _check_scene(env, 6, ("yellow", "blue"))
        assert (base.cubeA, base.cubeB) == (base.cubes["yellow"], base.cubes["blue"])
        on = np.array([0, 0, 0.04])
        top = _p(base.cubes["blue"]) + on
        _move(base.cubes["red"], top)  # another cube on the named base
        assert not _success(base)
        _move(base.cubes["red"], _p(base.cubes["red"]) + (0, 0.5, 0))
        _move(base.cubes["yellow"], _p(base.cubes["purple"]) + on)  # the named cube on another base
        assert not _success(base)
        _move(base.cubes["yellow"], top)
        assert _success(base)

        # A demonstration of seed 1 (variation 3: blue on red) records it and its training wordings.
        attempt = generate_one(env.env, "StackColorCube-v1", 1, tmp_path, GenerateOptions(image_size=32))
        assert attempt["success"]
        assert (base.cubeA.name, base.cubeB.name) == ("blue_cube", "red_cube")  # what the expert stacked
        episode = open_episode(tmp_path / "StackColorCube-v1" / "episodes" / "episode1")
        assert episode.variation == 3
        assert episode.instructions == list(env.spec.task_variations[3].training_instructions)
        assert episode.instructions[0] == "stack the blue cube on top of the red cube"
    finally:
        env.close()


@pytest.mark.needs_sim
def test_the_four_seeds_of_a_scene_show_the_same_objects_and_name_four_cubes():
    env = _env("PushColorCube-v1")
    try:
        poses, named = [], []
        for seed in range(4, 8):  # scene 1
            env.reset(seed, observe=False)
            base = env.env.unwrapped
            actors = [*base.cubes.values(), base.target_strip]
            poses.append(np.concatenate([np.concatenate([_p(a), a.pose.q[0].cpu().numpy()]) for a in actors]))
            named.append(base.obj.name)
        for p in poses[1:]:
            np.testing.assert_allclose(p, poses[0], atol=1e-6)
        assert sorted(named) == sorted(f"{c}_cube" for c in CUBE_COLORS)
        env.reset(8, observe=False)  # the next scene is another
        assert not np.allclose(_p(env.env.unwrapped.cubes["red"]), poses[0][:3])
    finally:
        env.close()
