"""Task variations, RLBench-style: one scene holds several plausible targets and the instruction says
which. Pure Python and NumPy (no simulator), so the bookkeeping and the scene layouts are testable
without ManiSkill; :mod:`vihe.sim.color_tasks` builds the scenes from them.

Each variation has its instruction, training paraphrases (recorded with every demonstration of the
variation; training draws among them) and held-out paraphrases, never recorded, for evaluating
whether a policy follows wordings it has not seen (``vihe sim eval --instructions paraphrase``).

The variation of an episode is a function of its seed alone (:func:`variation_of_seed`): seeds
``S .. S + N - 1`` cycle through every variation, and the :data:`SCENE_GROUP` seeds that share a
colour task's scene move as many different cubes as there are.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

import numpy as np

from vihe.errors import ConfigError

INSTRUCTION_MODES = ("own", "shuffled", "paraphrase")
"""What instruction an evaluated episode gets: ``own`` its variation's; ``shuffled`` another
variation's of the same task (never its own); ``paraphrase`` a held-out wording of its own."""


@dataclass(frozen=True)
class Variation:
    """One variation of a task.

    ``instruction``: the canonical wording (what ``vihe sim tasks`` lists and ``own`` gives);
    ``paraphrases``: other wordings recorded with its demonstrations; ``held_out``: wordings never
    recorded (``--instructions paraphrase``); ``colors``: the cubes it names, in the task's order
    (the one to move first, then the one it goes on, for stacking).
    """

    instruction: str
    paraphrases: tuple[str, ...] = ()
    held_out: tuple[str, ...] = ()
    colors: tuple[str, ...] = ()

    @property
    def training_instructions(self) -> tuple[str, ...]:
        """What a demonstration of this variation records: the instruction, then its paraphrases."""
        return (self.instruction, *self.paraphrases)


SCENE_GROUP = 4
"""Consecutive seeds that share one colour-task scene: seeds ``4k .. 4k + 3`` show the same cubes and
target and (their variations differing) name different cubes to move, so a policy that learns
from them cannot tell the cubes apart by the scene alone."""


def variation_of_seed(seed: int, count: int) -> int:
    """The variation number of the episode of ``seed`` among ``count`` variations.

    ``seed % count``, except where ``count = m * SCENE_GROUP`` with ``m > 1`` (StackColorCube's 12:
    variations ordered by the cube moved, ``m`` bases each): then ``(seed % G) * m + (seed // G) % m``,
    so each group of ``G`` seeds (one scene) moves ``G`` different cubes, and any ``count``
    consecutive seeds still give every variation once."""
    seed, group = int(seed), SCENE_GROUP
    if count > group and count % group == 0:
        m = count // group
        return (seed % group) * m + (seed // group) % m
    return seed % count


def episode_instruction(variations: tuple[Variation, ...], seed: int, mode: str = "own") -> str:
    """The instruction the episode of ``seed`` is given under ``mode`` (:data:`INSTRUCTION_MODES`).

    ``shuffled``: the instruction of variation ``(v + 1 + r) % n`` with ``r`` drawn in ``0 .. n - 2``
    from the seed, so never ``v`` itself; ``paraphrase``: one of variation ``v``'s held-out wordings,
    drawn from the seed. Both are deterministic per seed."""
    check_instruction_mode(variations, mode)
    v = variation_of_seed(seed, len(variations))
    draw = random.Random(seed)  # a seeded stream of its own: the same choice on every machine
    if mode == "own":
        return variations[v].instruction
    if mode == "shuffled":
        return variations[(v + 1 + draw.randrange(len(variations) - 1)) % len(variations)].instruction
    return draw.choice(variations[v].held_out)


def check_instruction_mode(variations: tuple[Variation, ...], mode: str, task: str = "the task") -> None:
    """Raise :class:`ConfigError` (param ``instructions``) unless ``mode`` can be applied to ``variations``."""
    if mode not in INSTRUCTION_MODES:
        raise ConfigError(
            f"instructions: expected one of {', '.join(INSTRUCTION_MODES)}, got {mode!r}", param="instructions"
        )
    if mode == "shuffled" and len(variations) < 2:
        raise ConfigError(
            f"instructions shuffled: {task} has one variation, so no other instruction to give; "
            "use a task with variations (vihe sim tasks lists them)",
            param="instructions",
        )
    if mode == "paraphrase" and not all(v.held_out for v in variations):
        raise ConfigError(
            f"instructions paraphrase: {task} has no held-out paraphrases; "
            "use a task with variations (vihe sim tasks lists them)",
            param="instructions",
        )


# --- the color tasks ---------------------------------------------------------------------------

CUBE_COLORS = {
    "red": (0.85, 0.1, 0.1, 1.0),
    "blue": (0.1, 0.25, 0.9, 1.0),
    "yellow": (0.95, 0.8, 0.1, 1.0),
    "purple": (0.55, 0.15, 0.75, 1.0),
}
"""The cubes of every color task (RGBA), all the same size. No green cube: PickColorCube's target
is a green sphere."""


def _color_variations(instruction: str, paraphrases: tuple[str, ...], held_out: tuple[str, ...]):
    return tuple(
        Variation(
            instruction.format(c), tuple(p.format(c) for p in paraphrases), tuple(h.format(c) for h in held_out), (c,)
        )
        for c in CUBE_COLORS
    )


PICK_COLOR_CUBE = _color_variations(
    "pick up the {} cube and move it to the green target",
    ("grasp the {} cube and bring it to the green target", "move the {} block to the green sphere"),
    ("take the {} block and carry it over to the green ball", "lift the {} cube up to the green goal"),
)
PUSH_COLOR_CUBE = _color_variations(
    "push the {} cube to the target",
    ("slide the {} cube onto the target region", "push the {} block onto the striped target"),
    ("nudge the {} cube forward until it sits on the target", "shove the {} block over to the target"),
)
STACK_COLOR_CUBE = tuple(
    Variation(
        f"stack the {a} cube on top of the {b} cube",
        (f"put the {a} cube on the {b} cube", f"place the {a} block on top of the {b} block"),
        (f"set the {a} cube down onto the {b} one", f"pile the {a} block onto the {b} block"),
        (a, b),
    )
    for a in CUBE_COLORS
    for b in CUBE_COLORS
    if a != b
)


# --- scene layouts ------------------------------------------------------------------------------

CUBE_HALF_SIZE = 0.02
CUBE_REGION = ((-0.1, 0.1), (-0.2, 0.2))
"""Where the cubes' centres are drawn (x range, y range; metres, table frame)."""
MIN_GAP = 0.1
"""Least distance between two cubes' centres: an open gripper descending on one never touches another."""
PATH_CLEARANCE = 0.07
"""Least distance from a cube's centre to the path any other cube could travel (in xy)."""
PUSH_DISTANCE = 0.2
"""How far in +x PushColorCube's target strip lies from the row of cubes (PushCube's 0.1 + goal radius)."""
PUSH_GOAL_RADIUS = 0.1
PUSH_ROW_JITTER = 0.02
"""How far (x, metres) each of PushColorCube's cubes may stand off the row's line."""
PUSH_STRIP_HALF_LENGTH = 0.3
"""Half the length (y) of PushColorCube's target strip: it spans the whole row of cubes."""
PICK_GOAL_HEIGHT = (0.1, 0.3)
"""Height range of PickColorCube's target above the table (ManiSkill's starts at the table: a low
target next to a distractor would make the carried cube sweep through it)."""


def scene_of_seed(seed: int) -> int:
    """The scene a seed shows (:data:`SCENE_GROUP`): the seed its layout is drawn from."""
    return int(seed) // SCENE_GROUP


@dataclass(frozen=True)
class Layout:
    """Cube positions ``(N, 3)`` (centres, in :data:`CUBE_COLORS` order), yaws ``(N,)`` (radians)
    and the goal ``(3,)``: PickColorCube's sphere; PushColorCube's target strip's centre (the named
    cube's own target is the strip in front of it, :func:`push_goal`); zeros for stacking."""

    cubes: np.ndarray
    yaws: np.ndarray
    goal: np.ndarray


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(N,)`` distances of ``points (N, 2)`` to the segment ``a``-``b``."""
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def push_goal(layout: Layout, cube: int) -> np.ndarray:
    """Where PushColorCube's cube ``cube`` (index in :data:`CUBE_COLORS`) must go: the strip's centre
    line, straight ahead of it. ``-> (3,)``."""
    return np.array([layout.goal[0], layout.cubes[cube, 1], 0.0])


def _paths_clear(task: str, xy: np.ndarray, goal: np.ndarray) -> bool:
    """Whether every cube the task could move has its path clear of every other cube (by
    :data:`PATH_CLEARANCE`): the layout then suits each variation alike."""
    n = len(xy)
    for i in range(n):
        if task == "PickColorCube-v1":
            paths = [(xy[i], goal[:2], [k for k in range(n) if k != i])]
        elif task == "PushColorCube-v1":  # from behind the pusher to the strip's far edge
            end = np.array([goal[0] + PUSH_GOAL_RADIUS, xy[i, 1]])
            paths = [(xy[i] - (0.07, 0.0), end, [k for k in range(n) if k != i])]
        else:  # stacking: onto any other cube (the base is the path's end, not in its way)
            paths = [(xy[i], xy[j], [k for k in range(n) if k not in (i, j)]) for j in range(n) if j != i]
        for start, end, others in paths:
            if _segment_distance(xy[others], start, end).min() < PATH_CLEARANCE:
                return False
    return True


def sample_layout(task: str, seed: int, tries: int = 10_000) -> Layout:
    """The scene of ``task`` (a color task id) for ``seed``, the same for every variation (drawn from
    :func:`scene_of_seed`): cubes :data:`MIN_GAP` apart and every cube's path (to the goal, to the
    strip ahead of it, or to any other cube it could be stacked on) clear of every other cube.
    PushColorCube's cubes stand in a row across the table with the target strip in front of all of
    them, so the strip does not point at the named cube."""
    rng = np.random.default_rng(scene_of_seed(seed))
    n = len(CUBE_COLORS)
    (x0, x1), (y0, y1) = CUBE_REGION
    for _ in range(tries):
        if task == "PushColorCube-v1":
            row = rng.uniform(x0, x1 - PUSH_DISTANCE / 2)
            xy = np.column_stack([row + rng.uniform(-PUSH_ROW_JITTER, PUSH_ROW_JITTER, n), rng.uniform(y0, y1, n)])
        else:
            xy = rng.uniform((x0, y0), (x1, y1), size=(n, 2))
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(n)
        if gaps.min() < MIN_GAP:
            continue
        if task == "PickColorCube-v1":
            goal = np.array([*rng.uniform(-0.1, 0.1, size=2), rng.uniform(*PICK_GOAL_HEIGHT)])
        elif task == "PushColorCube-v1":
            goal = np.array([row + PUSH_DISTANCE, 0.0, 0.0])
        elif task == "StackColorCube-v1":
            goal = np.zeros(3)
        else:
            raise ConfigError(f"no color-task layout for {task!r}")
        if not _paths_clear(task, xy, goal):
            continue
        yaws = rng.uniform(-np.pi, np.pi, size=n) if task != "PushColorCube-v1" else np.zeros(n)
        return Layout(np.column_stack([xy, np.full(n, CUBE_HALF_SIZE)]), yaws, goal)
    raise ConfigError(f"{task}: no layout of the cubes found for seed {seed} in {tries} tries")
