"""The colour-grounding probe: can VIHE learn to put its answer on the cube the instruction names,
and from how many samples? Scenes whose only difficulty is the colour word.

Each scene is a fused cloud (world frame, ManiSkill's workspace and table) of a table patch and the
colour tasks' four cubes (:data:`vihe.sim.variations.CUBE_COLORS`, 4 cm, at least 10 cm apart, yaw
uniform); the instruction is PickColorCube's, for a colour drawn per scene (training: its
instruction or one of its training paraphrases; held out: the instruction); the target is the
pre-grasp straight above the named cube, gripper open. Every training sample is a fresh scene (scene ``i`` of step
``k`` from a generator seeded by ``(seed, k)``), so nothing is seen twice and no scene can be
remembered: only reading the colour word finds the cube (``--scene-pool N``: N fixed scenes
instead, any colour asked of each, as a finite set of demonstrations holds). The held-out scenes are
each asked once per colour (the same scene, the four instructions).

Real data instead (``--data FOLDER``): the training samples are the first decisions (the frames before
the first keyframe: the approach to the named cube) of PickColorCube-v1 demonstrations, batched and
augmented as ``vihe train`` does, with their own proprioception and one of the episode's wordings.
``--eval-data FOLDER ...`` adds, at every evaluation, :func:`..colour_swap.swap_report` on those
demonstrations' first decisions (the same measure as ``colour_swap.py``): synthetic or real training,
the same question asked of real renders.

Per evaluation and stage: ``named``, the share of answers whose nearest cube (xy) is the named one
(a policy deaf to the words: 0.25); ``within_3cm`` of the named cube's centre (xy); ``spread``, the
median over scenes of the largest distance between the four instructions' answers (a deaf policy: 0).

    .venv/bin/python -m experiments.language_grounding.probe --init pretrained --samples 8000 \\
        --json experiments/language_grounding/results/colour_probe_pretrained.json
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import require_folders, write_json
from experiments.language_grounding.colour_swap import swap_report
from experiments.rotation_probe.probe import optimisation_step, proprio
from experiments.rotation_probe.scenes import WORKSPACE, ScenePool, box_surface, pad_clouds
from vihe.data.samples import default_cache_dir
from vihe.geometry.se3 import make_transform, matrix_to_pose
from vihe.policies.vihe.configuration import load_config
from vihe.policies.vihe.policy import VIHEPolicy
from vihe.sim.variations import CUBE_COLORS, CUBE_HALF_SIZE, CUBE_REGION, MIN_GAP, PICK_COLOR_CUBE
from vihe.training.config import TRAINING_PRESETS
from vihe.training.loop import augment_batch, load_datasets, step_generator
from vihe.training.optim import autocast_for, build_optimizer, build_scheduler

Tensor = torch.Tensor

COLORS = list(CUBE_COLORS)
EVAL_SEED = 99_991
POOL_SEED = 4_242
_DOWN = torch.diag(torch.tensor([1.0, -1.0, -1.0]))  # the fingers' z down onto the top


def draw_scene(generator: torch.Generator, table_points: int = 12000, density: float = 6.0) -> dict:
    """One scene: ``points (N, 3)``, ``colors (N, 3)``, the cubes' centres ``cubes (4, 3)`` and yaws
    ``(4,)`` (in :data:`COLORS` order)."""
    (x0, x1), (y0, y1) = CUBE_REGION
    while True:  # rejection, as the colour tasks place their cubes
        xy = torch.rand(4, 2, generator=generator) * torch.tensor([x1 - x0, y1 - y0]) + torch.tensor([x0, y0])
        gaps = torch.cdist(xy, xy) + torch.eye(4)
        if gaps.min() >= MIN_GAP:
            break
    yaws = (torch.rand(4, generator=generator) * 2 - 1) * math.pi
    h = CUBE_HALF_SIZE
    points, colors = [], []
    for i, name in enumerate(COLORS):
        p, c, normal = box_surface((0.0, 0.0, 0.0), (h, h, h), tuple(CUBE_COLORS[name][:3]), density, generator)
        seen = normal[:, 2] > -0.3  # no camera sees a bottom face
        cy, sy = math.cos(float(yaws[i])), math.sin(float(yaws[i]))
        R = torch.tensor([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        points.append(p[seen] @ R.T + torch.tensor([float(xy[i, 0]), float(xy[i, 1]), h]))
        colors.append(c[seen])
    table = torch.rand(table_points, 3, generator=generator) * torch.tensor([0.6, 0.6, 0.0]) - torch.tensor(
        [0.25, 0.3, 0.0]
    )
    under = torch.zeros(len(table), dtype=torch.bool)
    for i in range(4):  # the table under each cube's turned square is hidden
        c, sn = math.cos(float(yaws[i])), math.sin(float(yaws[i]))
        d = table[:, :2] - xy[i]
        local = torch.stack((c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]), -1)
        under |= local.abs().amax(-1) < h
    table = table[~under]
    table_colors = torch.tensor([0.55, 0.45, 0.35]) + torch.rand(len(table), 3, generator=generator) * 0.08
    cloud = torch.cat([*points, table])
    cloud = cloud + torch.randn(cloud.shape, generator=generator) * 0.001
    return {
        "points": cloud.float(),
        "colors": torch.cat([*colors, table_colors]).clamp(0, 1).float(),
        "cubes": torch.column_stack([xy, torch.full((4,), h)]),
        "yaws": yaws,
    }


PREGRASP_HEIGHT = 0.047
"""How far above the cube's centre the target lies: the expert's pre-grasp above it, gripper open."""


def grasp_pose(cube: Tensor, yaw: float) -> Tensor:
    """The target: the pre-grasp straight above the cube, fingers down and across a pair of its
    faces. A cube looks the same turned by 90 degrees, so of its four grasps the one within 45
    degrees of the expert's habit (yaw 90 degrees) is the answer. ``(3,) -> (7,)`` (xyz + xyzw)."""
    yaw = math.pi / 2 + ((yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4)
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = make_transform(Rz @ _DOWN, cube + torch.tensor([0.0, 0.0, PREGRASP_HEIGHT]))
    return matrix_to_pose(T[None])[0].float()


def training_batch(generator: torch.Generator, size: int, pool: ScenePool | None = None) -> dict:
    """``size`` scenes, each with a colour drawn and one of its training wordings: fresh ones, or
    drawn from ``pool`` (a fixed set, as a finite set of demonstrations is)."""
    if pool is not None:
        scenes = pool.choose(generator, size)
    else:
        scenes = [draw_scene(generator) for _ in range(size)]
    named = torch.randint(4, (size,), generator=generator)
    texts, poses = [], []
    for s, k in zip(scenes, named.tolist()):
        wordings = PICK_COLOR_CUBE[k].training_instructions
        texts.append(wordings[int(torch.randint(len(wordings), (1,), generator=generator))])
        poses.append(grasp_pose(s["cubes"][k], float(s["yaws"][k])))
    return {**pad_clouds(scenes), "instruction": texts, "pose": torch.stack(poses)}


def grounding_metrics(answers: np.ndarray, cubes: np.ndarray) -> dict:
    """``answers (S, 4, 3)``: scene s's answer to the instruction naming cube i; ``cubes (S, 4, 3)``:
    the cubes' centres. The shares of answers nearest (xy) the named cube and within 3 cm of it, and
    the median spread (cm) of a scene's four answers (module docstring)."""
    dist = np.linalg.norm(answers[:, :, None, :2] - cubes[:, None, :, :2], axis=-1)  # (S, instruction, cube)
    spread = np.linalg.norm(answers[:, :, None] - answers[:, None], axis=-1).max((1, 2)) * 100
    i = np.arange(answers.shape[1])
    return {
        "named": round(float((dist.argmin(-1) == i[None]).mean()), 4),
        "within_3cm": round(float((dist[:, i, i] < 0.03).mean()), 4),
        "spread_cm_median": round(float(np.median(spread)), 3),
    }


def evaluate(policy: VIHEPolicy, scenes: list[dict]) -> dict:
    """Every held-out scene asked once per colour (module docstring), per stage."""
    policy.eval()
    texts = [v.instruction for v in PICK_COLOR_CUBE]
    answers: dict[int, list] = {}
    with torch.no_grad():
        for s in scenes:
            b = pad_clouds([s] * 4)
            for r in policy.act(b["points"], b["colors"], b["valid"], proprio(4), texts):
                answers.setdefault(r.stage, []).append(r.pose[:, :3].cpu().numpy())  # (4 colours, 3)
    policy.train()
    cubes = np.stack([s["cubes"].numpy() for s in scenes])
    return {f"stage{stage}": grounding_metrics(np.stack(a), cubes) for stage, a in answers.items()}


FRESH_PREFIXES = ("network.lang_film.",)
"""Tensors a ``--set`` may add to the shipped policy (they start as initialised); any other missing
tensor stops the probe (a switch that would train a part of the network from scratch unnoticed)."""


def make_policy(init: str, overrides: list[str]) -> tuple[VIHEPolicy, list[str]]:
    """``pretrained``: the shipped VIHE (its config, the test-time ensemble off) with ``overrides``,
    the tensors a switch adds (for example ``network.language_film``) as initialised; ``scratch``:
    ``cpu-small`` initialised afresh. Returns the policy and the names of the tensors not loaded."""
    if init == "scratch":
        config = load_config("cpu-small", [f"workspace={list(WORKSPACE)}", *overrides])
        return VIHEPolicy(config, language=None), []
    from vihe.config import apply_overrides
    from vihe.policies.factory import make_policy as load

    shipped = load("pretrained", overrides=["action.test_time_yaws_deg=[]"])
    if not overrides:
        return shipped, []
    policy = VIHEPolicy(apply_overrides(shipped.config, overrides), language=shipped.language)
    missing, unexpected = policy.load_state_dict(shipped.state_dict(), strict=False)
    added = [m for m in missing if not m.startswith(FRESH_PREFIXES)]
    if unexpected or added:
        raise SystemExit(f"--set {' '.join(overrides)}: the shipped weights do not fit ({(unexpected + added)[:3]})")
    return policy, list(missing)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--init", choices=("pretrained", "scratch"), default="pretrained")
    parser.add_argument("--set", action="append", default=[], help="config overrides (key=value)")
    parser.add_argument("--samples", type=int, default=8000)
    parser.add_argument("--eval-every", type=int, default=2000)
    parser.add_argument("--eval-scenes", type=int, default=48)
    parser.add_argument(
        "--scene-pool", type=int, default=0, help="train on this many fixed scenes (0: a fresh scene per sample)"
    )
    parser.add_argument(
        "--data", default=None, help="train on the first decisions of these PickColorCube-v1 demonstrations (a folder)"
    )
    parser.add_argument(
        "--eval-data", nargs="*", default=[], help="PickColorCube-v1 folders whose first decisions each evaluation uses"
    )
    parser.add_argument("--lr", type=float, default=None, help="peak learning rate (default: cpu-small's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--max-minutes", type=float, default=None)
    parser.add_argument("--json", required=True)
    args = parser.parse_args(argv)
    folders = ([args.data] if args.data else []) + args.eval_data
    require_folders([args.data] if args.data else [])
    require_folders(args.eval_data, option="--eval-data")
    for folder in folders:
        if Path(folder).name != "PickColorCube-v1":
            parser.error(f"{folder}: expected a PickColorCube-v1 folder of demonstrations")
    if args.data and args.scene_pool:
        parser.error("--data and --scene-pool: one source of training samples")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    policy, fresh = make_policy(args.init, args.set)
    cache = default_cache_dir()  # `vihe train`'s preprocessing cache: clouds fused once per setting
    real = {f: load_datasets(policy.config, [f], cache, keyframes_only=True, progress=False) for f in args.eval_data}
    real_firsts = {f: d.indices_at_decision(0) for f, d in real.items()}
    texts = [v.instruction for v in PICK_COLOR_CUBE]
    train_set, train_firsts = None, []
    if args.data:
        train_set = load_datasets(policy.config, [args.data], cache, progress=False)
        train_firsts = train_set.indices_at_decision(0)
    settings = TRAINING_PRESETS["cpu-small"]
    if args.lr is not None:
        settings = dataclasses.replace(settings, lr=args.lr)
    steps = math.ceil(args.samples / settings.batch_size)
    optimizer = build_optimizer(policy.parameters(), settings)
    scheduler = build_scheduler(optimizer, settings, steps)
    autocast = autocast_for(settings.precision, torch.device("cpu"))
    g = torch.Generator().manual_seed(EVAL_SEED)
    scenes = [draw_scene(g) for _ in range(args.eval_scenes)]
    pool = ScenePool(draw_scene, args.scene_pool, torch.Generator().manual_seed(POOL_SEED)) if args.scene_pool else None
    header = {
        "init": args.init,
        "overrides": args.set,
        "fresh_tensors": fresh,
        "optimisation": {"lr": settings.lr, "batch_size": settings.batch_size, "warmup_steps": settings.warmup_steps},
        "samples": args.samples,
        "scene_pool": args.scene_pool,
        "data": args.data,
        "first_decision_samples": len(train_firsts) if args.data else None,
        "eval_data": {f: len(i) for f, i in real_firsts.items()},
        "eval_scenes": args.eval_scenes,
        "seed": args.seed,
        "threads": torch.get_num_threads(),
    }

    def measure() -> dict:  # held out; and on the pool's scenes themselves (can it tell them apart?)
        out = evaluate(policy, scenes)
        if pool is not None:
            out["pool_scenes"] = evaluate(policy, pool.scenes[: args.eval_scenes])
        for f, d in real.items():  # real renders' first decisions, colour_swap's measure
            out.setdefault("real_first_decisions", {})[f] = swap_report(policy, d, texts, real_firsts[f])
        return out

    curve = [{"samples": 0, "seconds": 0.0, **measure()}]
    print(curve[-1], flush=True)
    start, losses = time.time(), []
    policy.train()
    for step in range(steps):
        gen = step_generator(args.seed, step)
        if train_set is not None:  # real first decisions, as `vihe train` batches and augments them
            picks = torch.randint(len(train_firsts), (settings.batch_size,), generator=gen)
            batch = train_set.batch([train_firsts[int(i)] for i in picks], gen)
            augment_batch(batch, policy.config, gen)
        else:
            b = training_batch(gen, settings.batch_size, pool)
            B = len(b["instruction"])
            batch = {
                **{k: b[k] for k in ("points", "colors", "valid", "pose")},
                "proprio": proprio(B),
                "language": policy.encode_language(b["instruction"]),
                "open": torch.ones(B, dtype=torch.long),  # the pre-grasp: still open
                "collision": torch.ones(B, dtype=torch.long),
            }
        loss, _ = optimisation_step(policy, batch, gen, optimizer, scheduler, settings, autocast)
        losses.append(float(loss.detach()))
        seen = (step + 1) * settings.batch_size
        stop = args.max_minutes and time.time() - start > args.max_minutes * 60
        if seen % args.eval_every < settings.batch_size or step == steps - 1 or stop:
            point = {"samples": seen, "seconds": round(time.time() - start, 1)}
            point["train_loss_last_100"] = round(sum(losses[-100:]) / len(losses[-100:]), 4)
            point.update(measure())
            curve.append(point)
            print(point, flush=True)
            write_json(args.json, {**header, "partial": True, "curve": curve})
        if stop:
            print(f"stopped at {seen} samples: --max-minutes {args.max_minutes}", flush=True)
            break
    write_json(args.json, {**header, "minutes": round((time.time() - start) / 60, 2), "curve": curve})


if __name__ == "__main__":
    main()
