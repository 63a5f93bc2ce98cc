"""``vihe sim generate``: successful expert demonstrations as native episodes, in parallel, resumable.

Layout: ``OUT/<task>/episodes/episode<seed>/`` (see :mod:`vihe.data.native`), plus
``OUT/<task>/attempts.json`` recording every seed tried and whether the expert succeeded, so a
rerun continues where the last one stopped and never retries a failed seed.

With perturbations (``--perturb``, :mod:`vihe.sim.perturb`: demonstrations in randomised scenes,
for training a policy to ignore what they change) each seed's scene is built with the values its
seed draws, the expert solves that scene, the recorded depth carries the noise, and the episode's
``perturbation`` (and its attempt record) says what was applied.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path

from vihe.data.samples import episode_samples
from vihe.io import write_json


@dataclass(frozen=True)
class GenerateOptions:
    image_size: int = 128
    frame_stride: int = 10
    max_attempts_factor: int = 4  # give up on a task after episodes x this many seeds


def _attempts_file(out: Path, task: str) -> Path:
    return out / task / "attempts.json"


def _load_attempts(out: Path, task: str) -> dict[str, dict]:
    path = _attempts_file(out, task)
    return json.loads(path.read_text()) if path.is_file() else {}


def episode_language(task: str, seed: int) -> tuple[int, tuple[str, ...]]:
    """What the demonstration of ``task`` at ``seed`` records about language: its variation number
    and its training instructions (the variation's instruction first, then its paraphrases; never
    the held-out ones)."""
    from vihe.sim.maniskill import task_spec

    spec = task_spec(task)
    variation = spec.variation_of(seed)
    return variation, spec.task_variations[variation].training_instructions


def generate_one(env, task: str, seed: int, out: Path, options: GenerateOptions, perturbation=None) -> dict:
    """Run the expert for ``seed``; on success write the episode. Returns the attempt record.
    ``perturbation``: the :class:`~vihe.sim.perturb.EpisodePerturbation` the scene of ``env`` was
    built with for this seed, if any (its depth noise goes on the rendered frames)."""
    from vihe.data.recording import write_episode
    from vihe.sim.demos import MANISKILL_STOPPING_DELTA, demonstration_keyframes, record_expert, render_frame
    from vihe.sim.maniskill import SCENE_SETTINGS

    t0 = time.perf_counter()
    trajectory = record_expert(env, task, seed)
    record = {
        "seed": seed,
        "success": trajectory.success,
        "expert_s": round(trajectory.seconds, 3),
        "frames": trajectory.num_frames,
    }
    if perturbation is not None:
        record["perturbation"] = perturbation.record()
    if not trajectory.success:
        return record
    keyframes, labels = demonstration_keyframes(trajectory)
    starts = sorted({s.frame for s in episode_samples(keyframes, trajectory.num_frames, options.frame_stride)})
    t1 = time.perf_counter()
    observations = {f: render_frame(env, trajectory, f) for f in starts}
    if perturbation is not None and perturbation.depth_noise is not None:
        for f in starts:  # in frame order: the noise stream draws the same at every run
            for view in observations[f].cameras.values():
                view.depth = perturbation.noisy_depth(view.depth)
    render_s = time.perf_counter() - t1
    frames = {
        "gripper_pose": trajectory.keyposes(keyframes),  # the commanded pose where contact blocked a keyframe
        "gripper_open": trajectory.gripper_open,
        "gripper_joint_positions": trajectory.finger_positions,
        "joint_positions": trajectory.joint_positions,
        "joint_velocities": trajectory.joint_velocities,
        "ignore_collisions": labels,
    }
    variation, instructions = episode_language(task, seed)
    write_episode(
        out / task / "episodes" / f"episode{seed}",
        task=task,
        seed=seed,
        variation=variation,
        instructions=list(instructions),
        frames=frames,
        keyframes=keyframes,
        observations=observations,
        settings=SCENE_SETTINGS,
        extra={
            "collision_rule": "contact moves",
            "stopping_delta": MANISKILL_STOPPING_DELTA,
            "keyframe_rule": "arm stops + ends of planned moves",
        }
        | ({"perturbation": record["perturbation"]} if perturbation is not None else {}),
    )
    record.update(
        keyframes=keyframes,
        rendered=len(starts),
        render_ms_per_frame=round(render_s / len(starts) * 1e3, 1),
        total_s=round(time.perf_counter() - t0, 2),
    )
    return record


def _worker(task: str, seeds: list[int], out: str, options: GenerateOptions, perturbations: tuple, queue) -> None:
    from vihe.sim.maniskill import make_env

    try:
        if perturbations:
            from vihe.sim.maniskill_env import ManiSkillEnv

            sim = ManiSkillEnv(task, image_size=options.image_size, perturbations=perturbations)
            env = sim.env
        else:  # as before perturbations existed: one scene, the expert's own resets
            sim, env = None, make_env(task, image_size=options.image_size)
    except Exception as exc:  # noqa: BLE001 - report every seed as failed instead of hanging the parent
        for seed in seeds:
            queue.put({"seed": seed, "success": False, "error": f"environment: {type(exc).__name__}: {exc}"})
        queue.put(None)
        return
    try:
        for seed in seeds:
            try:
                perturbation = None
                if sim is not None:
                    sim.episode_context(seed)  # the seed's perturbed scene, built; the expert solves it
                    perturbation = sim.perturbation
                queue.put(generate_one(env, task, seed, Path(out), options, perturbation))
            except Exception as exc:  # noqa: BLE001 - a crashing seed is recorded, never fatal to the run
                queue.put({"seed": seed, "success": False, "error": f"{type(exc).__name__}: {exc}"})
    finally:
        env.close()
        queue.put(None)


def generate(
    tasks: list[str],
    episodes: int,
    out: str | Path,
    *,
    seed: int = 0,
    workers: int = 1,
    options: GenerateOptions | None = None,
    progress: bool = True,
    perturb=None,
) -> dict:
    """Write ``episodes`` successful demonstrations per task. ``-> {task: summary}``. ``perturb``:
    ``--perturb``'s text (or perturbations): every demonstration in a scene perturbed by its seed."""
    from tqdm import tqdm

    from vihe.sim.maniskill import _import_maniskill, task_spec
    from vihe.sim.maniskill_env import ManiSkillEnv
    from vihe.sim.runner import task_perturbations

    for task in tasks:
        task_spec(task)  # unknown task names fail before anything runs
    _, per_task = task_perturbations(ManiSkillEnv, tasks, perturb)
    _import_maniskill()  # a missing sim extra fails here, with the install hint
    options = options or GenerateOptions()
    out = Path(out)
    summary = {}
    for task in tasks:
        task_spec(task)
        attempts = _load_attempts(out, task)
        _check_same_perturbations(out, task, attempts, per_task[task])
        have = sum(
            1
            for a in attempts.values()
            if a.get("success") and (out / task / "episodes" / f"episode{a['seed']}").is_dir()
        )
        bar = tqdm(total=episodes, initial=min(have, episodes), desc=f"demos {task}", unit="demo", disable=not progress)
        next_seed = seed
        limit = seed + episodes * options.max_attempts_factor
        while have < episodes and next_seed < limit:
            batch = []
            while len(batch) < (episodes - have) and next_seed < limit:
                if str(next_seed) not in attempts:
                    batch.append(next_seed)
                next_seed += 1
            if not batch:
                break
            ctx = mp.get_context("spawn")
            queue = ctx.Queue()
            chunks = [batch[i::workers] for i in range(workers) if batch[i::workers]]
            procs = [
                ctx.Process(target=_worker, args=(task, c, str(out), options, per_task[task], queue)) for c in chunks
            ]
            for p in procs:
                p.start()
            finished = 0
            while finished < len(procs):
                record = queue.get()
                if record is None:
                    finished += 1
                    continue
                attempts[str(record["seed"])] = record
                write_json(_attempts_file(out, task), attempts, indent=1)
                if record.get("success"):
                    have += 1
                    bar.update(1)
            for p in procs:
                p.join()
        bar.close()
        tried = list(attempts.values())
        summary[task] = {
            "episodes": have,
            "seeds_tried": len(tried),
            "expert_success": sum(a.get("success", False) for a in tried) / max(1, len(tried)),
            "expert_s_mean": _mean([a.get("expert_s") for a in tried]),
            "render_ms_per_frame": _mean([a.get("render_ms_per_frame") for a in tried]),
            "seconds_per_episode": _mean([a.get("total_s") for a in tried]),
        }
    return summary


def _check_same_perturbations(out: Path, task: str, attempts: dict[str, dict], perturbations: tuple) -> None:
    """Refuse to add demonstrations to ``OUT/<task>`` made with other perturbation factors than
    those it holds (a dataset of plain and perturbed episodes mixed would say neither)."""
    from vihe.errors import VIHEError

    wanted = sorted(p.factor for p in perturbations)
    for seed, attempt in attempts.items():
        have = sorted(attempt.get("perturbation", {}))
        if attempt.get("success") and have != wanted:
            raise VIHEError(
                f"{out / task}: holds demonstrations made with perturbations {have or 'none'} (seed {seed}), "
                f"this run asks for {wanted or 'none'}; write them into another --out"
            )


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return round(sum(values) / len(values), 3) if values else None
