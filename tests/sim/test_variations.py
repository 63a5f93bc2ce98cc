"""Task variations without the simulator: which variation a seed gets, what its demonstration
records, what ``--instructions shuffled`` / ``paraphrase`` give, the colour tasks' layouts, and
``vihe sim tasks``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vihe.cli import main
from vihe.errors import ConfigError
from vihe.sim.generate import episode_language
from vihe.sim.maniskill import COLOR_TASKS, SUITE, TASKS, task_spec
from vihe.sim.maniskill_env import ManiSkillEnv
from vihe.sim.reach import PointReachEnv
from vihe.sim.runner import EnvRunner
from vihe.sim.variations import (
    CUBE_COLORS,
    CUBE_HALF_SIZE,
    CUBE_REGION,
    MIN_GAP,
    PATH_CLEARANCE,
    PUSH_DISTANCE,
    PUSH_GOAL_RADIUS,
    PUSH_ROW_JITTER,
    PUSH_STRIP_HALF_LENGTH,
    SCENE_GROUP,
    episode_instruction,
    push_goal,
    sample_layout,
    scene_of_seed,
)

SEEDS = range(60)


def test_the_variation_comes_from_the_seed_and_names_its_cubes():
    counts = {task: len(spec.task_variations) for task, spec in COLOR_TASKS.items()}
    assert counts == {"PickColorCube-v1": 4, "PushColorCube-v1": 4, "StackColorCube-v1": 12}
    # Four variations: the seed modulo four. StackColorCube's twelve (the moved cube, then its base):
    # seed s has (s % 4) * 3 + (s // 4) % 3, worked out by hand for seeds 0-7.
    assert [COLOR_TASKS["PickColorCube-v1"].variation_of(s) for s in range(6)] == [0, 1, 2, 3, 0, 1]
    assert [COLOR_TASKS["StackColorCube-v1"].variation_of(s) for s in range(8)] == [0, 3, 6, 9, 1, 4, 7, 10]
    for task, spec in COLOR_TASKS.items():
        variations = spec.task_variations
        assert len({v.instruction for v in variations}) == len(variations), task  # each one its own words
        for start in (0, 5, 400001):  # any len(variations) consecutive seeds give each variation once
            seeds = range(start, start + len(variations))
            assert sorted(spec.variation_of(s) for s in seeds) == list(range(len(variations))), (task, start)
        for group in range(0, 40, SCENE_GROUP):  # the seeds of one scene move four different cubes
            moved = {variations[spec.variation_of(s)].colors[0] for s in range(group, group + SCENE_GROUP)}
            assert moved == set(CUBE_COLORS), (task, group)
        for v in variations:
            assert all(c in CUBE_COLORS for c in v.colors)
            # Every wording names the variation's cubes, in its order (stacking: the moved one first).
            for text in (*v.training_instructions, *v.held_out):
                positions = [text.index(f" {c} ") for c in v.colors]
                assert positions == sorted(positions), text
                assert not any(f" {c} " in text for c in CUBE_COLORS if c not in v.colors), text
    assert COLOR_TASKS["StackColorCube-v1"].task_variations[3].colors == ("blue", "red")
    for task in TASKS:  # the shipped suite: one variation each, its one instruction
        assert [v.instruction for v in task_spec(task).task_variations] == [task_spec(task).instructions[0]]


@pytest.mark.parametrize("task", [*COLOR_TASKS, "PickCube-v1"])
def test_a_demonstration_records_its_variation_and_only_training_wordings(task):
    spec = task_spec(task)
    for seed in (0, 5, 13, 100001):
        variation, instructions = episode_language(task, seed)
        own = spec.task_variations[spec.variation_of(seed)]
        assert variation == spec.variation_of(seed)
        assert instructions[0] == own.instruction == episode_instruction(spec.task_variations, seed, "own")
        assert set(instructions) == set(own.training_instructions)
        assert not set(instructions) & {h for v in spec.task_variations for h in v.held_out}
    if task != "PickCube-v1":
        assert len(instructions) >= 3  # paraphrases to train on


@pytest.mark.parametrize("task", list(COLOR_TASKS))
def test_shuffled_gives_another_variation_and_paraphrase_a_held_out_wording(task):
    variations = COLOR_TASKS[task].task_variations
    instructions = [v.instruction for v in variations]
    training = {t for v in variations for t in v.training_instructions}
    given = {}
    for seed in range(1200):
        own = variations[COLOR_TASKS[task].variation_of(seed)]
        shuffled = episode_instruction(variations, seed, "shuffled")
        assert shuffled in instructions and shuffled != own.instruction, seed
        assert shuffled == episode_instruction(variations, seed, "shuffled")  # deterministic per seed
        paraphrase = episode_instruction(variations, seed, "paraphrase")
        assert paraphrase in own.held_out and paraphrase not in training, seed
        given.setdefault(own.instruction, set()).add(shuffled)
    # Not a fixed neighbour: over the seeds, every variation is shown every other one's instruction.
    assert all(len(others) == len(variations) - 1 for others in given.values())


def test_tasks_without_variations_refuse_shuffled_and_paraphrase():
    for mode in ("shuffled", "paraphrase"):
        with pytest.raises(ConfigError, match=f"instructions {mode}: PickCube-v1") as caught:
            ManiSkillEnv.check_instructions("PickCube-v1", mode)
        assert caught.value.param == "instructions"
        with pytest.raises(ConfigError, match=f"instructions {mode}: PointReach-v0 has no variations"):
            EnvRunner(["PointReach-v0"], 1, env_class=PointReachEnv, instructions=mode)
    ManiSkillEnv.check_instructions("PickCube-v1", "own")
    ManiSkillEnv.check_instructions("StackColorCube-v1", "shuffled")
    with pytest.raises(ConfigError, match="instructions: expected one of own, shuffled, paraphrase, got 'loud'"):
        EnvRunner(["PointReach-v0"], 1, env_class=PointReachEnv, instructions="loud")


def test_the_runner_records_the_instruction_each_episode_is_given():
    report = EnvRunner(["PointReach-v0"], 2, seed=7, env_class=PointReachEnv, progress=False).run(NoMove())
    assert report["instructions"] == "own"
    for record in report["tasks"]["PointReach-v0"]["records"]:
        env = PointReachEnv()
        env.reset(record["seed"])
        assert record["instruction"] == env.instruction and record["variation"] == 0  # a task with one


class NoMove:
    def reset(self):
        pass

    def select_action(self, observation, instruction):
        return None


def _segment_distance(p, a, b):
    t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
    return np.linalg.norm(p - (a + t * (b - a)))


@pytest.mark.parametrize("task", list(COLOR_TASKS))
def test_layouts_keep_the_cubes_apart_and_every_path_clear_whichever_cube_is_named(task):
    firsts = []
    for seed in SEEDS:
        layout = sample_layout(task, seed)
        np.testing.assert_array_equal(layout.cubes, sample_layout(task, seed).cubes)  # per seed
        xy = layout.cubes[:, :2]
        (x0, x1), (y0, y1) = CUBE_REGION
        jitter = PUSH_ROW_JITTER if task == "PushColorCube-v1" else 0.0  # a row's cubes stand a little off it
        assert ((xy >= (x0 - jitter, y0)) & (xy <= (x1, y1))).all()
        if task == "PushColorCube-v1":  # the strip lies in front of every cube
            assert (np.abs(xy[:, 1]) < PUSH_STRIP_HALF_LENGTH - CUBE_HALF_SIZE).all()
        gaps = [np.linalg.norm(xy[i] - xy[j]) for i in range(4) for j in range(i)]
        assert min(gaps) >= MIN_GAP
        # Every cube a variation could name has its path clear of all the others.
        for moved in range(4):
            if task == "PickColorCube-v1":
                assert 0.1 <= layout.goal[2] <= 0.3
                paths = [(xy[moved], layout.goal[:2], set(range(4)) - {moved})]
            elif task == "PushColorCube-v1":
                goal = push_goal(layout, moved)
                np.testing.assert_allclose(goal[:2], (layout.goal[0], xy[moved, 1]))  # straight ahead
                assert layout.goal[0] - xy[moved, 0] == pytest.approx(PUSH_DISTANCE, abs=PUSH_ROW_JITTER)
                paths = [(xy[moved] - (0.07, 0), goal[:2] + (PUSH_GOAL_RADIUS, 0), set(range(4)) - {moved})]
            else:
                paths = [(xy[moved], xy[base], set(range(4)) - {moved, base}) for base in range(4) if base != moved]
            for start, end, others in paths:
                for i in others:
                    assert _segment_distance(xy[i], start, end) >= PATH_CLEARANCE, (seed, moved, i)
        firsts.append(xy[0])
    assert len({tuple(np.round(p, 6)) for p in firsts}) == len(SEEDS) // SCENE_GROUP  # a scene per group of seeds


@pytest.mark.parametrize("task", list(COLOR_TASKS))
def test_consecutive_seeds_share_a_scene_and_name_different_cubes(task):
    spec = COLOR_TASKS[task]
    assert SCENE_GROUP == 4
    for group in (0, 7, 100000):
        seeds = range(SCENE_GROUP * group, SCENE_GROUP * (group + 1))
        assert {scene_of_seed(s) for s in seeds} == {group}
        layouts = [sample_layout(task, s) for s in seeds]
        for layout in layouts[1:]:
            np.testing.assert_array_equal(layout.cubes, layouts[0].cubes)
            np.testing.assert_array_equal(layout.yaws, layouts[0].yaws)
            np.testing.assert_array_equal(layout.goal, layouts[0].goal)
        named = {spec.task_variations[spec.variation_of(s)].colors for s in seeds}
        assert len(named) == SCENE_GROUP  # one scene, four different answers
    other = sample_layout(task, SCENE_GROUP)
    assert not np.array_equal(other.cubes, sample_layout(task, SCENE_GROUP - 1).cubes)


def test_sim_tasks_lists_every_task_with_its_variations(capsys):
    assert main(["sim", "tasks", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    assert list(listing) == list(SUITE)
    assert listing["PickColorCube-v1"]["variations"] == [
        "pick up the red cube and move it to the green target",
        "pick up the blue cube and move it to the green target",
        "pick up the yellow cube and move it to the green target",
        "pick up the purple cube and move it to the green target",
    ]
    assert listing["PushCube-v1"]["variations"] == ["push the cube to the target region"]
    assert listing["PushCube-v1"]["held_out"] == [[]]
    stack = listing["StackColorCube-v1"]
    assert (
        len(set(stack["variations"])) == 12 and stack["variations"][3] == "stack the blue cube on top of the red cube"
    )
    assert stack["paraphrases"][3] == [
        "put the blue cube on the red cube",
        "place the blue block on top of the red block",
    ]
    assert main(["sim", "tasks"]) == 0
    text = capsys.readouterr().out
    assert "PushColorCube-v1 (4 variations)\n  0: push the red cube to the target\n" in text
    assert "PlugCharger-v1 (1 variation)\n  0: plug the charger into the receptacle\n" in text


def test_sim_eval_refuses_an_instruction_mode_a_task_cannot_take(capsys):
    for mode in ("shuffled", "paraphrase"):
        assert main(["sim", "eval", "--policy", "oracle", "--tasks", "PickCube-v1", "--instructions", mode]) == 2
        err = capsys.readouterr().err
        assert f"vihe sim: error: --instructions {mode}: PickCube-v1" in err
    with pytest.raises(SystemExit) as caught:
        main(["sim", "eval", "--policy", "oracle", "--tasks", "PickColorCube-v1", "--instructions", "mine"])
    assert caught.value.code == 2
    assert "invalid choice: 'mine'" in capsys.readouterr().err


def test_every_task_of_the_suite_has_an_expert_and_a_task_spec_takes_one_kind_of_wording():
    from vihe.sim.demos import EXPERTS
    from vihe.sim.maniskill import TaskSpec

    assert set(EXPERTS) == set(SUITE)
    for wording in ({}, {"instructions": ("a",), "variations": COLOR_TASKS["PushColorCube-v1"].variations}):
        with pytest.raises(ConfigError, match="give either instructions or variations"):
            TaskSpec("X-v1", **wording)
