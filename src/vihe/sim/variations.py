"""Task variations, RLBench-style: one scene holds several plausible targets and the instruction says
which. Pure Python and NumPy (no simulator), so the bookkeeping and the scene layouts are testable
without ManiSkill; :mod:`vihe.sim.color_tasks` builds the scenes from them.

Each variation has its instruction, training paraphrases (recorded with every demonstration of the
variation; training draws among them) and held-out paraphrases, never recorded, for evaluating
whether a policy follows wordings it has not seen (``vihe sim eval --instructions paraphrase``).

The variation of an episode is a function of its seed alone: ``seed % len(variations)``
(:func:`variation_of_seed`), so seeds ``S .. S + N - 1`` cycle through every variation.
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


def variation_of_seed(seed: int, count: int) -> int:
    """The variation number of the episode of ``seed`` among ``count`` variations."""
    return int(seed) % count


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
"""Least distance from a distractor's centre to the path the chosen cube travels (in xy)."""
PUSH_DISTANCE = 0.2
"""How far in +x PushColorCube's target lies from the chosen cube (PushCube's 0.1 + goal radius)."""
PUSH_GOAL_RADIUS = 0.1
PICK_GOAL_HEIGHT = (0.1, 0.3)
"""Height range of PickColorCube's target above the table (ManiSkill's starts at the table: a low
target next to a distractor would make the carried cube sweep through it)."""


@dataclass(frozen=True)
class Layout:
    """Cube positions ``(N, 3)`` (centres, in :data:`CUBE_COLORS` order), yaws ``(N,)`` (radians)
    and the goal ``(3,)`` (PickColorCube's sphere, PushColorCube's target centre; zeros for stacking)."""

    cubes: np.ndarray
    yaws: np.ndarray
    goal: np.ndarray


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(N,)`` distances of ``points (N, 2)`` to the segment ``a``-``b``."""
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def sample_layout(task: str, variation: Variation, seed: int, tries: int = 10_000) -> Layout:
    """The scene of ``task`` (a color task id) for ``variation``, drawn from ``seed``: cubes
    :data:`MIN_GAP` apart, every distractor :data:`PATH_CLEARANCE` away from the chosen cube's path
    (to the goal, or to the cube it is stacked on) and, for pushing, off the target."""
    rng = np.random.default_rng(seed)
    names = list(CUBE_COLORS)
    chosen = [names.index(c) for c in variation.colors]
    (x0, x1), (y0, y1) = CUBE_REGION
    for _ in range(tries):
        xy = rng.uniform((x0, y0), (x1, y1), size=(len(names), 2))
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(names))
        if gaps.min() < MIN_GAP:
            continue
        start = xy[chosen[0]]
        goal = np.zeros(3)
        if task == "PickColorCube-v1":
            goal = np.array([*rng.uniform(-0.1, 0.1, size=2), rng.uniform(*PICK_GOAL_HEIGHT)])
            path = (start, goal[:2])
        elif task == "PushColorCube-v1":
            goal = np.array([start[0] + PUSH_DISTANCE, start[1], 0.0])
            path = (start - (0.07, 0.0), goal[:2] + (PUSH_GOAL_RADIUS, 0.0))  # from behind the pusher to the far rim
        elif task == "StackColorCube-v1":
            path = (start, xy[chosen[1]])
        else:
            raise ConfigError(f"no color-task layout for {task!r}")
        others = np.array([i for i in range(len(names)) if i not in chosen])
        if _segment_distance(xy[others], *path).min() < PATH_CLEARANCE:
            continue
        if task == "PushColorCube-v1" and np.linalg.norm(xy[others] - goal[:2], axis=1).min() < PUSH_GOAL_RADIUS + 0.03:
            continue
        yaws = rng.uniform(-np.pi, np.pi, size=len(names)) if task != "PushColorCube-v1" else np.zeros(len(names))
        return Layout(np.column_stack([xy, np.full(len(names), CUBE_HALF_SIZE)]), yaws, goal)
    raise ConfigError(f"{task}: no layout of the cubes found for seed {seed} in {tries} tries")
