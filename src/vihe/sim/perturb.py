"""Perturbations of a simulated episode, as COLOSSEUM measures robustness: ``--perturb FACTOR[:LEVEL],...``.

A :class:`Perturbation` names a factor (and its level, where it has levels); :func:`draw_episode`
turns the factors into one episode's values (:class:`EpisodePerturbation`), drawn from the
episode's seed on streams of their own: ``numpy.random.default_rng([seed, PERTURB_STREAM, k])``
for the k-th factor of :data:`FACTORS`. The task's own use of the seed (ManiSkill's scene
sampling) never reads these generators, so a perturbed episode has the same initial scene as the
plain one, and each factor's values do not depend on which other factors are on.

Factors (ranges as COLOSSEUM's configs, where it has the factor):

- ``camera_pose``: every fixed camera moved by a position offset uniform in [-0.1, 0.1]^3 m (world
  axes) and turned by Euler angles uniform in [-0.05, 0.05]^3 rad (``xyz``, about the camera's own
  axes); the observation's extrinsics are the moved camera's.
- ``depth_noise[:light|mid|heavy]``: Gaussian noise on a fraction of the valid depth pixels of every
  camera, sigma a fraction of that image's valid depth range (:data:`DEPTH_NOISE_LEVELS`, default ``mid``).
- ``table_color``, ``object_color`` (the manipulated objects), ``receiver_color`` (the goal or
  receiving object): an RGB colour uniform in [0.25, 1]^3, replacing the material's colour and texture.
- ``light``: an RGB offset uniform in [0, 0.5]^3 added to the ambient light and another to every
  directional light, then all of them scaled by a factor uniform in [0.5, 1.5].
- ``distractors``: 1 or 2 extra objects (a cube of half size, or a sphere of radius, uniform in
  [0.015, 0.025] m; colour uniform in [0, 1]^3) resting on free table space, clear of every task object.
- ``physics``: the manipulated objects' mass scaled by a factor uniform in [0.5, 1.5] and their
  static and dynamic friction by another, uniform in [0.5, 1.5].
- ``object_size``: the task's cube scaled by a factor uniform in [0.75, 1.25] (the tasks whose one
  cube's size the task itself reads everywhere: :data:`vihe.sim.perturb_maniskill.SIZE_TASKS`).
- ``table_texture``, ``background``: a procedural texture (:class:`Texture`: checker, stripes
  (vertical, horizontal or diagonal) or smooth noise between two colours uniform in [0, 1]^3, an
  even number of cells in 2-12 across, tiling without seams) on the table top, or on
  the floor (the backdrop of ManiSkill's table scene; beyond it the views are empty). COLOSSEUM
  draws its textures from a folder of images; vihe downloads nothing, so it makes them from the
  seed. With ``table_color`` on too, the table's texture is tinted by that colour.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from vihe.errors import ConfigError

FACTORS = (
    "camera_pose",
    "depth_noise",
    "table_color",
    "object_color",
    "receiver_color",
    "light",
    "distractors",
    "physics",
    "object_size",
    "table_texture",
    "background",
)
"""The known factors, in the order ``all`` applies them (a factor's RNG stream is its index here,
so a new factor goes last)."""

PERTURB_STREAM = 0x0C0105
"""Second word of every perturbation generator's seed: keeps them apart from any other use of the episode seed."""

DEPTH_NOISE_LEVELS = {"light": (0.2, 0.05), "mid": (0.5, 0.1), "heavy": (0.8, 0.1)}
"""``depth_noise`` levels: (fraction of valid pixels, sigma as a fraction of the image's valid depth range)."""

LEVELS = {"depth_noise": DEPTH_NOISE_LEVELS}
DEFAULT_LEVELS = {"depth_noise": "mid"}

CAMERA_POSITION_M = 0.1
CAMERA_EULER_RAD = 0.05
COLOR_RANGE = (0.25, 1.0)
LIGHT_OFFSET = (0.0, 0.5)
LIGHT_SCALE = (0.5, 1.5)
DISTRACTOR_SIZE_M = (0.015, 0.025)
PHYSICS_SCALE = (0.5, 1.5)
SIZE_SCALE = (0.75, 1.25)
TEXTURE_KINDS = ("checker", "stripes", "noise")
TEXTURE_CELLS = (2, 12)
STRIPE_DIRECTIONS = ((1, 0), (0, 1), (1, 1), (1, -1))
TEXTURE_PIXELS = 256


@dataclass(frozen=True)
class Perturbation:
    """One factor of :data:`FACTORS` at one level (``None`` for a factor without levels; a factor
    with levels gets its default)."""

    factor: str
    level: str | None = None

    def __post_init__(self) -> None:
        if self.factor not in FACTORS:
            raise ConfigError(
                f"perturb: unknown factor {self.factor!r}; known: {', '.join(FACTORS)} (or 'all')", param="perturb"
            )
        levels = LEVELS.get(self.factor)
        if levels is None:
            if self.level is not None:
                raise ConfigError(f"perturb: {self.factor} has no levels, got {self.level!r}", param="perturb")
        elif self.level is None:
            object.__setattr__(self, "level", DEFAULT_LEVELS[self.factor])
        elif self.level not in levels:
            raise ConfigError(
                f"perturb: {self.factor} level {self.level!r}; known: {', '.join(levels)}", param="perturb"
            )

    @classmethod
    def parse(cls, text: str) -> Perturbation:
        """``"name"`` or ``"name:level"``."""
        name, _, level = text.strip().partition(":")
        return cls(name, level or None)

    def __str__(self) -> str:
        return self.factor if self.level is None else f"{self.factor}:{self.level}"


def parse_perturbations(text: str | Sequence[str] | None) -> tuple[Perturbation, ...]:
    """``"camera_pose,depth_noise:heavy"`` (or a list of such items) as perturbations in
    :data:`FACTORS` order; ``all`` is every factor at its default level. A factor named twice is an error."""
    if text is None:
        return ()
    items = [s for part in ([text] if isinstance(text, str) else text) for s in part.split(",") if s.strip()]
    if any(s.strip() == "all" for s in items):
        if len(items) > 1:
            raise ConfigError("perturb: 'all' goes alone", param="perturb")
        return tuple(Perturbation(f) for f in FACTORS)
    parsed = [Perturbation.parse(s) for s in items]
    factors = [p.factor for p in parsed]
    for f in factors:
        if factors.count(f) > 1:
            raise ConfigError(f"perturb: {f} given twice", param="perturb")
    return tuple(sorted(parsed, key=lambda p: FACTORS.index(p.factor)))


def names_all(text: str | Sequence[str] | None) -> bool:
    """Whether ``text`` (as :func:`parse_perturbations` reads it) is ``all``."""
    if text is None:
        return False
    items = [s.strip() for part in ([text] if isinstance(text, str) else text) for s in part.split(",")]
    return [s for s in items if s] == ["all"]


def factor_rng(seed: int, factor: str) -> np.random.Generator:
    """The generator of ``factor``'s values in the episode of ``seed`` (its own stream)."""
    return np.random.default_rng([int(seed), PERTURB_STREAM, FACTORS.index(factor)])


def euler_xyz_to_matrix(euler: Sequence[float]) -> np.ndarray:
    """``(3, 3)`` rotation of intrinsic ``xyz`` Euler angles (rad): ``Rx(a) @ Ry(b) @ Rz(c)``."""
    a, b, c = (float(v) for v in euler)
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rx @ ry @ rz


def add_depth_noise(depth: np.ndarray, fraction: float, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """``depth`` ``(H, W)`` metres (NaN: no reading) with Gaussian noise on ``round(fraction * n)``
    of its ``n`` valid pixels, chosen uniformly without repetition; the noise's standard deviation
    is ``sigma`` times the valid depth range (max - min). A pixel pushed to depth <= 0 reads
    nothing (NaN), as the simulator's zero depth does. Returns a new array."""
    out = np.array(depth, dtype=np.float32, copy=True)
    valid = np.flatnonzero(np.isfinite(out))
    count = round(fraction * valid.size)
    if count == 0:
        return out
    scale = float(sigma * (out.flat[valid].max() - out.flat[valid].min()))
    hit = rng.choice(valid, size=count, replace=False)
    noisy = out.flat[hit] + rng.normal(0.0, scale, size=count).astype(np.float32)
    noisy[noisy <= 0] = np.nan
    out.flat[hit] = noisy
    return out


def _round(values) -> list[float]:
    return [round(float(v), 5) for v in np.ravel(values)]


def _position(positions: list, i: int) -> list[float] | None:
    return _round(positions[i]) if i < len(positions) and positions[i] is not None else None


@dataclass(frozen=True)
class Distractor:
    """An extra object: ``shape`` ``"cube"`` (``size`` its half size) or ``"sphere"`` (``size`` its radius), metres."""

    shape: str
    size: float
    color: tuple[float, float, float]


@dataclass(frozen=True)
class Texture:
    """A procedural texture that tiles (the table and the floor repeat it): ``kind`` of
    :data:`TEXTURE_KINDS` between ``colors`` (two RGB in [0, 1]), ``cells`` periods across the image
    (even: checks and stripes, like the noise, match across the image's edges); ``direction`` the
    stripes' normal in cells, one of :data:`STRIPE_DIRECTIONS`; ``seed`` draws the noise's cell
    values. :meth:`image` makes it."""

    kind: str
    colors: tuple[tuple[float, float, float], tuple[float, float, float]]
    cells: int
    direction: tuple[int, int] = (1, 0)
    seed: int = 0

    def image(self, pixels: int = TEXTURE_PIXELS) -> np.ndarray:
        """``(pixels, pixels, 3)`` uint8 RGB: per pixel ``colors[0] * (1 - t) + colors[1] * t``, with
        ``t`` the checker's parity, the stripe's parity (of ``direction . (x, y)``), or the noise's
        bilinear value in [0, 1] on a grid that wraps around."""
        # pixel centres in half-pixels, so the cell a centre falls in is an exact integer division
        twice = np.meshgrid(2 * np.arange(pixels) + 1, 2 * np.arange(pixels) + 1, indexing="xy")
        half_cells, (x, y) = 2 * pixels, ((c * self.cells) / (2 * pixels) for c in twice)
        if self.kind == "checker":
            t = ((twice[0] * self.cells // half_cells) + (twice[1] * self.cells // half_cells)) % 2
        elif self.kind == "stripes":
            along = self.direction[0] * twice[0] + self.direction[1] * twice[1]
            t = (along * self.cells // half_cells) % 2
        elif self.kind == "noise":
            grid = np.random.default_rng(self.seed).uniform(0.0, 1.0, (self.cells, self.cells))
            grid = np.pad(grid, ((0, 1), (0, 1)), mode="wrap")  # the last row and column are the first
            x0 = np.minimum(np.floor(x).astype(int), self.cells - 1)  # the last pixel stays in the last cell
            y0 = np.minimum(np.floor(y).astype(int), self.cells - 1)
            fx, fy = x - x0, y - y0
            t = (
                grid[y0, x0] * (1 - fx) * (1 - fy)
                + grid[y0, x0 + 1] * fx * (1 - fy)
                + grid[y0 + 1, x0] * (1 - fx) * fy
                + grid[y0 + 1, x0 + 1] * fx * fy
            )
        else:
            raise ConfigError(f"texture: unknown kind {self.kind!r}; known: {', '.join(TEXTURE_KINDS)}")
        c0, c1 = (np.asarray(c, dtype=np.float64) for c in self.colors)
        rgb = c0 * (1 - t[..., None]) + c1 * t[..., None]
        return np.round(np.clip(rgb, 0.0, 1.0) * 255).astype(np.uint8)

    def record(self) -> dict:
        return {
            "kind": self.kind,
            "colors": [_round(c) for c in self.colors],
            "cells": self.cells,
            "direction": list(self.direction),
            "seed": self.seed,
        }


def draw_texture(rng: np.random.Generator) -> Texture:
    """A :class:`Texture` drawn from ``rng``: kind, two colours, an even number of cells in
    :data:`TEXTURE_CELLS`, a stripe direction, a noise seed."""
    return Texture(
        str(rng.choice(TEXTURE_KINDS)),
        tuple(tuple(float(v) for v in rng.uniform(0.0, 1.0, 3)) for _ in range(2)),
        2 * int(rng.integers(TEXTURE_CELLS[0] // 2, TEXTURE_CELLS[1] // 2 + 1)),
        STRIPE_DIRECTIONS[int(rng.integers(len(STRIPE_DIRECTIONS)))],
        int(rng.integers(0, 2**31)),
    )


@dataclass
class EpisodePerturbation:
    """One episode's drawn values of its perturbations (``None``: that factor is off).

    ``camera_pose``: per camera name ``(position offset (3,), xyz Euler angles (3,))``;
    ``depth_noise``: ``(fraction, sigma)``; colours: RGB in [0, 1]; ``light``: ``(ambient offset
    (3,), directional offset (3,), scale)``; ``physics``: ``(mass scale, friction scale)``;
    ``object_size``: the cube's scale; ``table_texture``, ``background``: a :class:`Texture`.
    ``depth_rng`` draws the noise of each observation in turn; ``distractor_positions`` are filled
    in where the env placed the distractors (xyz, world; ``None``: no free spot, left off the table).
    """

    seed: int
    camera_pose: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
    depth_noise: tuple[float, float] | None = None
    table_color: tuple[float, float, float] | None = None
    object_color: tuple[float, float, float] | None = None
    receiver_color: tuple[float, float, float] | None = None
    light: tuple[np.ndarray, np.ndarray, float] | None = None
    distractors: tuple[Distractor, ...] | None = None
    physics: tuple[float, float] | None = None
    object_size: float | None = None
    table_texture: Texture | None = None
    background: Texture | None = None
    depth_rng: np.random.Generator | None = None
    distractor_positions: list[list[float] | None] = field(default_factory=list)

    def noisy_depth(self, depth: np.ndarray) -> np.ndarray:
        """``depth`` with this episode's depth noise (the next draw of its stream), or as it is."""
        if self.depth_noise is None:
            return depth
        return add_depth_noise(depth, *self.depth_noise, self.depth_rng)

    def placement_rng(self) -> np.random.Generator:
        """A fresh generator for the distractors' places (the same at every call: placing twice gives the same)."""
        return np.random.default_rng([self.seed, PERTURB_STREAM, FACTORS.index("distractors"), 1])

    def record(self) -> dict:
        """The values applied, JSON-ready (what an episode's record keeps)."""
        out: dict = {}
        if self.camera_pose is not None:
            out["camera_pose"] = {
                name: {"position_delta_m": _round(dp), "euler_delta_rad": _round(de)}
                for name, (dp, de) in self.camera_pose.items()
            }
        if self.depth_noise is not None:
            out["depth_noise"] = {"fraction": self.depth_noise[0], "sigma": self.depth_noise[1]}
        for name in ("table_color", "object_color", "receiver_color"):
            if getattr(self, name) is not None:
                out[name] = _round(getattr(self, name))
        if self.light is not None:
            ambient, directional, scale = self.light
            out["light"] = {
                "ambient_add": _round(ambient),
                "directional_add": _round(directional),
                "scale": _round(scale)[0],
            }
        if self.distractors is not None:
            out["distractors"] = [
                {"shape": d.shape, "size_m": _round(d.size)[0], "color": _round(d.color)}
                | {"position": _position(self.distractor_positions, i)}
                for i, d in enumerate(self.distractors)
            ]
        if self.physics is not None:
            out["physics"] = {"mass_scale": _round(self.physics[0])[0], "friction_scale": _round(self.physics[1])[0]}
        if self.object_size is not None:
            out["object_size"] = {"scale": _round(self.object_size)[0]}
        for name in ("table_texture", "background"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name).record()
        return out


def draw_episode(perturbations: Sequence[Perturbation], seed: int, cameras: Sequence[str]) -> EpisodePerturbation:
    """The values of ``perturbations`` in the episode of ``seed``; ``cameras``: the fixed cameras
    ``camera_pose`` moves."""
    draw = EpisodePerturbation(seed=int(seed))
    for p in perturbations:
        rng = factor_rng(seed, p.factor)
        if p.factor == "camera_pose":
            draw.camera_pose = {
                name: (
                    rng.uniform(-CAMERA_POSITION_M, CAMERA_POSITION_M, 3),
                    rng.uniform(-CAMERA_EULER_RAD, CAMERA_EULER_RAD, 3),
                )
                for name in cameras
            }
        elif p.factor == "depth_noise":
            draw.depth_noise, draw.depth_rng = DEPTH_NOISE_LEVELS[p.level], rng
        elif p.factor in ("table_color", "object_color", "receiver_color"):
            setattr(draw, p.factor, tuple(float(v) for v in rng.uniform(*COLOR_RANGE, 3)))
        elif p.factor == "light":
            draw.light = (
                rng.uniform(*LIGHT_OFFSET, 3),
                rng.uniform(*LIGHT_OFFSET, 3),
                float(rng.uniform(*LIGHT_SCALE)),
            )
        elif p.factor == "distractors":
            draw.distractors = tuple(
                Distractor(
                    str(rng.choice(["cube", "sphere"])),
                    float(rng.uniform(*DISTRACTOR_SIZE_M)),
                    tuple(float(v) for v in rng.uniform(0.0, 1.0, 3)),
                )
                for _ in range(int(rng.integers(1, 3)))
            )
        elif p.factor == "physics":
            draw.physics = (float(rng.uniform(*PHYSICS_SCALE)), float(rng.uniform(*PHYSICS_SCALE)))
        elif p.factor == "object_size":
            draw.object_size = float(rng.uniform(*SIZE_SCALE))
        elif p.factor in ("table_texture", "background"):
            setattr(draw, p.factor, draw_texture(rng))
    return draw


def free_spot(
    rng: np.random.Generator,
    radius: float,
    footprints: Sequence[tuple[np.ndarray, np.ndarray]],
    region: tuple[tuple[float, float], tuple[float, float]],
    gap: float,
    tries: int = 200,
) -> np.ndarray | None:
    """An ``(x, y)`` in ``region`` ``((x0, x1), (y0, y1))`` whose disc of ``radius`` is at least ``gap``
    from every footprint (xy boxes ``(low (2,), high (2,))``); ``None`` after ``tries`` draws."""
    for _ in range(tries):
        xy = np.array([rng.uniform(*region[0]), rng.uniform(*region[1])])
        clear = all(
            np.linalg.norm(np.maximum(0.0, np.maximum(low - xy, xy - high))) >= radius + gap for low, high in footprints
        )
        if clear:
            return xy
    return None
