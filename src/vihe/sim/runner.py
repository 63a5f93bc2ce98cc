"""The env runner: ``EnvRunner(tasks, episodes, seed).run(policy) -> dict``.

It owns what an evaluation is made of, as diffusion_policy's ``BaseImageRunner`` does: the
environments (any :class:`~vihe.sim.env_base.EnvBase`; ManiSkill by default), the seeds, the
worker processes, the videos and the report; the policy only answers
``select_action(observation, instruction)``. Every policy, the oracle included, runs through the
same episode loop:

* the episode starts at ``env.reset(seed)``; a privileged policy first gets the env's
  :class:`~vihe.policies.base.EpisodeContext` (the oracle runs the expert there);
* each decision observes (unless the policy does not observe), asks for an action and executes
  it; the episode ends at the first success, after ``max_keyframe_steps`` decisions (a timeout),
  or when the policy returns ``None`` (then the scene settles and is scored);
* an exception the env declares (:attr:`~vihe.sim.env_base.EnvBase.rollout_exceptions`: the
  simulator's, the planner's) is a failed episode with its error recorded; any other exception,
  and anything a policy that does not read the simulator raises, stops the run: it is a bug.

With ``workers`` > 1 the (task, seed) episodes are dealt round-robin to spawned processes, each
building its own envs and its own copy of the policy (``build_policy``); the report is the
serial one: the same records, in seed order.
"""

from __future__ import annotations

import copy
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import numpy as np

from vihe.errors import ConfigError
from vihe.policies.base import Policy, PrivilegedPolicy
from vihe.sim.perturb import Perturbation, names_all, parse_perturbations
from vihe.sim.variations import INSTRUCTION_MODES

MAX_KEYFRAME_STEPS = 25


class _PolicyRaised(Exception):
    """Carries what a policy that does not read the simulator raised past the episode's guard of
    rollout exceptions, which may share its type (a torch ``RuntimeError``)."""

    def __init__(self, error: Exception) -> None:
        super().__init__(str(error))
        self.error = error


def _ask(call: Callable, *args):
    try:
        return call(*args)
    except Exception as exc:
        raise _PolicyRaised(exc) from exc


class EnvRunner:
    """Closed-loop success of a policy on simulated tasks.

    Args:
        tasks: task names (for ManiSkill, :data:`vihe.sim.maniskill.SUITE`).
        episodes: seeds per task, ``seed .. seed + episodes - 1``.
        image_size: the observation cameras' resolution.
        max_keyframe_steps: decisions per episode before it times out.
        video_dir: with it, one video per episode in ``video_dir/<task>/seed<S>.mp4``.
        workers: processes running episodes at once (1: all in this process).
        env_class: the :class:`~vihe.sim.env_base.EnvBase` adapter (default: ManiSkill's), built
            as ``env_class(task, image_size=..., video=...)`` once per task and process.
        instructions: what each episode is told (:data:`vihe.sim.variations.INSTRUCTION_MODES`):
            ``own`` its variation's instruction; ``shuffled`` another variation's; ``paraphrase``
            a held-out wording of its own. The latter two need tasks with variations.
        perturb: what every episode perturbs (:func:`vihe.sim.perturb.parse_perturbations`'s
            text or its result), drawn from each episode's seed; each record's ``perturbation``
            holds the values applied. ``"all"`` is every factor a task can take (a task without a
            receiving object gets no ``receiver_color``); factors named one by one must all apply.
    """

    def __init__(
        self,
        tasks: list[str],
        episodes: int,
        seed: int = 0,
        image_size: int = 128,
        max_keyframe_steps: int = MAX_KEYFRAME_STEPS,
        video_dir: str | Path | None = None,
        progress: bool = True,
        *,
        workers: int = 1,
        env_class: type | None = None,
        instructions: str = "own",
        perturb: str | Sequence[str] | tuple[Perturbation, ...] = (),
    ) -> None:
        if env_class is None:
            from vihe.sim.maniskill_env import ManiSkillEnv

            env_class = ManiSkillEnv
        if max_keyframe_steps < 1:
            raise ConfigError(
                f"max_keyframe_steps: expected >= 1, got {max_keyframe_steps}", param="max_keyframe_steps"
            )
        if workers < 1:
            raise ConfigError(f"workers: expected >= 1, got {workers}", param="workers")
        if image_size < 1:
            raise ConfigError(f"image_size: expected >= 1 pixel, got {image_size}", param="image_size")
        if instructions not in INSTRUCTION_MODES:
            raise ConfigError(
                f"instructions: expected one of {', '.join(INSTRUCTION_MODES)}, got {instructions!r}",
                param="instructions",
            )
        for task in tasks:
            env_class.check_task(task)  # unknown names fail before any simulator starts
            env_class.check_instructions(task, instructions)
        self.perturbations, self.task_perturbations = task_perturbations(env_class, tasks, perturb)
        self.instructions = instructions
        self.tasks, self.episodes, self.seed = list(tasks), episodes, seed
        self.image_size, self.max_keyframe_steps = image_size, max_keyframe_steps
        self.video_dir, self.progress = video_dir, progress
        self.workers, self.env_class = workers, env_class

    def run(
        self, policy: Policy | None = None, name: str | None = None, *, build_policy: Callable[[], Policy] | None = None
    ) -> dict:
        """Evaluate a policy on every task: ``policy`` itself (one process only) or
        ``build_policy``, a picklable callable without arguments that returns one (each worker
        process calls it for its own copy). Returns the report (JSON-ready): per task the success
        rate over the counted episodes, counts of move failures, timeouts and errors, the failure
        causes and every episode's record."""
        if (policy is None) == (build_policy is None):
            raise ConfigError("run: give either policy or build_policy")
        pairs = [(task, s) for task in self.tasks for s in range(self.seed, self.seed + self.episodes)]
        workers = min(self.workers, len(pairs))
        if workers > 1:
            if build_policy is None:
                raise ConfigError(f"workers: {workers} processes build their own policy: pass build_policy")
            policy_name, records = self._run_in_workers(build_policy, pairs, workers)
        else:
            policy = policy if policy is not None else build_policy()
            policy_name, records = _policy_name(policy), self.run_episodes(policy, pairs)
        report = {
            "policy": name or policy_name,
            "seed": self.seed,
            "image_size": self.image_size,
            "max_keyframe_steps": self.max_keyframe_steps,
            "instructions": self.instructions,
            "perturb": [str(p) for p in self.perturbations],
            "tasks": {task: task_entry(records.get(task, [])) for task in self.tasks},
        }
        report["mean"] = float(np.mean([t["success"] for t in report["tasks"].values()])) if report["tasks"] else 0.0
        return report

    def run_episodes(
        self, policy: Policy, pairs: list[tuple[str, int]], link: _WorkerLink | None = None
    ) -> dict[str, list[dict]]:
        """The episodes ``pairs`` (task, seed) of ``policy`` in this process, one env per task;
        ``-> {task: records}`` in the order given. ``link``: a worker's line to the parent (each
        finished episode reported; stop early when another worker has failed)."""
        from tqdm import tqdm

        records: dict[str, list[dict]] = {}
        for task in dict.fromkeys(t for t, _ in pairs):
            seeds = [s for t, s in pairs if t == task]
            if link is not None and link.stop.is_set():
                break
            env = self.env_class(task, image_size=self.image_size, video=bool(self.video_dir))
            if self.task_perturbations.get(task):
                env.set_perturbations(self.task_perturbations[task])
            try:
                for s in tqdm(seeds, desc=f"eval {task}", unit="episode", disable=not self.progress):
                    if link is not None and link.stop.is_set():
                        break
                    record, bug = {"seed": s}, None
                    try:
                        self.run_episode(env, policy, s, record)
                    except _PolicyRaised as raised:
                        bug = raised.error
                    except env.rollout_exceptions as exc:  # the simulator's: a failed episode, the run goes on
                        record.update(success=False, error=f"{type(exc).__name__}: {exc}")
                    if bug is not None:
                        raise bug  # outside the except block: the policy's error as it was, no wrapper chained
                    records.setdefault(task, []).append(record)
                    if self.video_dir:
                        record["video"] = env.save_video(f"{self.video_dir}/{task}/seed{s}")
                    if link is not None:
                        link.done.put(1)
            finally:
                env.close()
        return records

    def run_episode(self, env, policy: Policy, seed: int, record: dict) -> dict:
        """One episode of ``policy`` in ``env`` at ``seed``, filling ``record`` as it goes (so a
        failed episode still leaves what happened before it). What a plain policy raises comes
        out wrapped in ``_PolicyRaised``, which :meth:`run_episodes` unwraps."""
        privileged = isinstance(policy, PrivilegedPolicy)
        observes = not privileged or policy.observes
        # A privileged policy reads the simulator: what it raises may be the simulator's. A plain
        # one's every exception is its own (_ask), whatever its type.
        ask = (lambda call, *args: call(*args)) if privileged else _ask
        perturbed = bool(self.task_perturbations.get(env.task))
        if privileged:
            record.update(policy.begin_episode(env.episode_context(seed)))
            if perturbed:  # the scene the expert ran in
                record["perturbation"] = env.perturbation_record()
            if record.get("expert_success") is False:
                return record  # nothing to score on this seed; it does not count
        env.reset(seed, observe=observes)
        if perturbed:
            record["perturbation"] = env.perturbation_record()
        ask(policy.reset)
        instruction = env.episode_instruction(self.instructions)
        record["variation"], record["instruction"] = env.variation, instruction
        t0 = time.perf_counter()
        moves, success, ended = [], False, False
        record["keyposes"] = trace = []  # one entry per decision, filled as it goes (a crash keeps them)
        for _ in range(self.max_keyframe_steps):
            obs = env.observe() if observes else None
            action = ask(policy.select_action, obs, instruction)
            if action is None:  # the policy has nothing more to do: let the scene settle, then score
                success, ended = env.settle(), True
                break
            moves.append(env.execute(action))
            trace.append(keypose_entry(action, moves[-1], env.task_metrics()))
            if env.success():
                success = True
                break
        record.update(
            success=success,
            keyframe_steps=len(moves),
            failures=sum(m.status != "ok" for m in moves),
            failed_moves=[m.status for m in moves if m.status != "ok"],
            timed_out=not (success or ended),
            seconds=round(time.perf_counter() - t0, 3),
            planning_ms=round(float(np.mean([m.planning_ms for m in moves])), 2) if moves else 0.0,
            task_metrics=env.task_metrics(),
        )
        if privileged:
            record.update(policy.episode_info())
        return record

    def _run_in_workers(self, build_policy, pairs, workers: int) -> tuple[str, dict[str, list[dict]]]:
        from tqdm import tqdm

        quiet = copy.copy(self)
        quiet.progress = False  # one bar, here
        threads = max(1, (os.cpu_count() or 1) // workers)
        records: dict[str, list[dict]] = {}
        names = []
        bar = tqdm(total=len(pairs), desc=f"eval ({workers} workers)", unit="episode", disable=not self.progress)
        # spawn, not fork: a forked child inherits the parent's simulator, renderer and torch threads.
        context = mp.get_context("spawn")
        with context.Manager() as manager, ProcessPoolExecutor(workers, mp_context=context) as pool:
            link = _WorkerLink(manager.Queue(), manager.Event())
            pending = {
                pool.submit(_worker, quiet, build_policy, pairs[i::workers], threads, link) for i in range(workers)
            }
            try:
                while pending:
                    finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                    while not link.done.empty():  # the bar moves with every finished episode
                        bar.update(link.done.get())
                    for job in finished:
                        name, done = job.result()  # a worker's error (a policy's bug) stops the run here
                        names.append(name)
                        for task, task_records in done.items():
                            records.setdefault(task, []).extend(task_records)
            except BaseException:
                link.stop.set()  # the other workers stop after their current episode
                raise
        bar.close()
        for task_records in records.values():
            task_records.sort(key=lambda r: r["seed"])
        return names[0], records


def task_perturbations(env_class, tasks, perturb) -> tuple[tuple, dict[str, tuple]]:
    """``perturb`` (``--perturb``'s text, or perturbations) parsed, and per task of ``tasks`` the
    perturbations its episodes get: with ``all``, those the task can take; factors named one by one
    must all apply (a :class:`ConfigError` naming the task and factor otherwise)."""
    perturb = () if perturb is None else perturb
    parsed = not isinstance(perturb, str) and all(isinstance(p, Perturbation) for p in perturb)
    perturbations = tuple(perturb) if parsed else parse_perturbations(perturb)
    per_task: dict[str, tuple] = {}
    for task in tasks:
        if names_all(perturb):
            per_task[task] = _applicable(env_class, task, perturbations)
        else:
            env_class.check_perturbations(task, perturbations)
            per_task[task] = perturbations
    return perturbations, per_task


def _applicable(env_class, task: str, perturbations: tuple) -> tuple:
    """Those of ``perturbations`` the env's ``task`` can take (an error if none)."""
    kept = []
    for p in perturbations:
        try:
            env_class.check_perturbations(task, (p,))
        except ConfigError:
            continue
        kept.append(p)
    if not kept:
        raise ConfigError(f"perturb all: {task} takes none of the perturbations", param="perturb")
    return tuple(kept)


class _WorkerLink:
    """What a worker process shares with the runner: a queue it reports each finished episode
    on, and an event telling it to stop early (another worker failed)."""

    def __init__(self, done, stop) -> None:
        self.done, self.stop = done, stop


def _worker(
    runner: EnvRunner, build_policy, pairs, threads: int, link: _WorkerLink
) -> tuple[str, dict[str, list[dict]]]:
    """A worker process's share of the episodes: its own policy copy, torch on ``threads`` threads."""
    import torch

    torch.set_num_threads(threads)
    policy = build_policy()
    return _policy_name(policy), runner.run_episodes(policy, pairs, link)


def _policy_name(policy) -> str:
    return getattr(policy, "name", type(policy).__name__)


def keypose_entry(action, move, metrics: dict) -> dict:
    """One decision of an episode, JSON-ready: what the policy asked for (pose xyz + xyzw, open,
    collision avoidance), how the move went (status, where the arm ended against the target) and
    the task's own evaluation of the scene after it (``env.evaluate()``), so that a failed episode
    shows at which keypose it went wrong, not only that it did."""
    return {
        "pose": [round(float(v), 4) for v in action.pose],
        "open": bool(action.gripper_open),
        "collision_avoidance": bool(action.collision_avoidance),
        "status": move.status,
        "position_error_mm": round(float(move.position_error_mm), 2),
        "rotation_error_deg": round(float(move.rotation_error_deg), 2),
        "task_metrics": metrics,
    }


def task_entry(records: list[dict]) -> dict:
    """A task's figures from its episodes' records. Every started episode counts, except seeds a
    privileged policy could not score (``expert_success`` False: the oracle's expert failed)."""
    counted = [r for r in records if r.get("expert_success") is not False]
    entry = {
        "success": float(np.mean([bool(r.get("success")) for r in counted])) if counted else 0.0,
        "episodes": len(counted),
        "seeds": len(records),
        "failures": int(sum(r.get("failures", 0) for r in records)),
        "timeouts": int(sum(bool(r.get("timed_out")) for r in records)),
        "errors": int(sum("error" in r for r in records)),
        "failure_causes": failure_causes(records),
        "records": records,
    }
    if any("expert_success" in r for r in records):
        entry["expert_success"] = float(np.mean([bool(r.get("expert_success")) for r in records]))
    return entry


def failure_cause(record: dict) -> str | None:
    """Why an episode failed (None if it succeeded or could not be scored): ``error`` (it raised),
    ``timeout`` (all its keyframe steps used), the first failed move's status (``ik_failed``,
    ``plan_failed``) of a policy that ended by itself, or ``not_achieved`` (every move went
    through and the policy ended, the task is not done)."""
    if record.get("success") or record.get("expert_success") is False:
        return None
    if "error" in record:
        return "error"
    if record.get("timed_out"):
        return "timeout"
    if record.get("failed_moves"):
        return record["failed_moves"][0]
    return "not_achieved"


def failure_causes(records: list[dict]) -> dict[str, int]:
    """Counts of :func:`failure_cause` over the failed episodes."""
    causes: dict[str, int] = {}
    for r in records:
        cause = failure_cause(r)
        if cause is not None:
            causes[cause] = causes.get(cause, 0) + 1
    return dict(sorted(causes.items()))


def format_table(report: dict) -> str:
    lines = ["| task | success | episodes | expert success | move failures | timeouts |", "|---|---|---|---|---|---|"]
    for task, t in report["tasks"].items():
        expert = f"{t['expert_success']:.2f}" if "expert_success" in t else "-"
        lines.append(
            f"| {task} | {t['success']:.2f} | {t['episodes']} | {expert} | {t['failures']} | {t.get('timeouts', 0)} |"
        )
    lines.append(f"| mean | {report['mean']:.2f} | | | | |")
    return "\n".join(lines)
