"""The ManiSkill env runner: ``ManiSkillRunner(tasks, episodes, seed).run(policy) -> dict``.

It owns what an evaluation is made of, as diffusion_policy's ``BaseImageRunner`` does: the
environments, the seeds, the executor that moves the arm between keyposes, the videos and the
report; the policy only answers ``select_action(observation, instruction)``. Every policy, the
oracle included, runs through the same episode loop:

* the episode starts at ``env.reset(seed)``; a privileged policy first gets the
  :class:`~vihe.policies.base.EpisodeContext` (the oracle runs the expert there);
* each decision renders the cameras (unless the policy does not observe), asks for an action and
  executes it with the sensors off; the episode ends at the first success, after
  ``max_keyframe_steps`` decisions (a timeout), or when the policy returns ``None`` (then the
  scene settles and is scored);
* an exception is a failed episode with its error recorded, never the end of the run.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np

from vihe.errors import ConfigError
from vihe.policies.base import EpisodeContext, PrivilegedPolicy

MAX_KEYFRAME_STEPS = 25


class VideoRecorder:
    """Frames of the env's render camera every ``every`` control steps, saved as mp4 (imageio,
    which ManiSkill brings) or, without it, as an animated GIF."""

    def __init__(self, env, every: int = 2) -> None:
        self.env, self.every, self.frames, self.count = env, every, [], 0

    def __call__(self) -> None:
        self.count += 1
        if self.count % self.every == 0:
            image = self.env.render()
            image = image[0] if getattr(image, "ndim", 3) == 4 else image
            self.frames.append(np.asarray(image.cpu() if hasattr(image, "cpu") else image, dtype=np.uint8))

    def save(self, path) -> str:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not self.frames:
            return ""
        try:
            import imageio.v2 as imageio

            out = path.with_suffix(".mp4")
            imageio.mimwrite(out, self.frames, fps=20)
        except Exception:  # noqa: BLE001 - no ffmpeg backend: fall back to a GIF
            from PIL import Image

            out = path.with_suffix(".gif")
            images = [Image.fromarray(f) for f in self.frames]
            images[0].save(out, save_all=True, append_images=images[1:], duration=50, loop=0)
        self.frames, self.count = [], 0
        return str(out)


class ManiSkillRunner:
    """Closed-loop success of a policy on ManiSkill tasks.

    Args:
        tasks: task names (:data:`vihe.sim.maniskill.TASKS`).
        episodes: seeds per task, ``seed .. seed + episodes - 1``.
        image_size: the observation cameras' resolution.
        max_keyframe_steps: decisions per episode before it times out.
        video_dir: with it, one video per episode in ``video_dir/<task>/seed<S>.mp4``.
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
    ) -> None:
        from vihe.sim.maniskill import task_spec

        if max_keyframe_steps < 1:
            raise ConfigError(f"max_keyframe_steps: expected >= 1, got {max_keyframe_steps}")
        for task in tasks:
            task_spec(task)  # unknown names fail before any simulator starts
        self.tasks, self.episodes, self.seed = list(tasks), episodes, seed
        self.image_size, self.max_keyframe_steps = image_size, max_keyframe_steps
        self.video_dir, self.progress = video_dir, progress

    def run(self, policy, name: str | None = None) -> dict:
        """Evaluate ``policy`` on every task; returns the report (JSON-ready): per task the success
        rate over the counted episodes, counts of move failures, timeouts and errors, the failure
        causes and every episode's record."""
        from tqdm import tqdm

        from vihe.sim.executor import KeyposeExecutor
        from vihe.sim.maniskill import _import_maniskill, make_env, task_spec

        _import_maniskill()
        report = {
            "policy": name or getattr(policy, "name", type(policy).__name__),
            "seed": self.seed,
            "max_keyframe_steps": self.max_keyframe_steps,
            "tasks": {},
        }
        for task in self.tasks:
            video = {"render_mode": "rgb_array", "human_render_camera_configs": {"width": 256, "height": 256}}
            env = make_env(task, image_size=self.image_size, **(video if self.video_dir else {}))
            spec = task_spec(task)
            executor = KeyposeExecutor(
                env, direct_move=spec.direct_move, speed=spec.joint_speed, closing_command=spec.closing_command
            )
            recorder = VideoRecorder(env) if self.video_dir else None
            executor.on_step = recorder  # frames only while the executor moves the arm
            records = []
            seeds = range(self.seed, self.seed + self.episodes)
            for s in tqdm(seeds, desc=f"eval {task}", unit="episode", disable=not self.progress):
                record = {"seed": s}
                try:
                    self.run_episode(env, executor, policy, task, s, record)
                except Exception as exc:  # noqa: BLE001 - a crash is a failed episode, never the end of the run
                    record.update(success=False, error=f"{type(exc).__name__}: {exc}")
                records.append(record)
                if recorder is not None:
                    record["video"] = recorder.save(f"{self.video_dir}/{task}/seed{s}")
            env.close()
            report["tasks"][task] = task_entry(records)
        report["mean"] = float(np.mean([t["success"] for t in report["tasks"].values()])) if report["tasks"] else 0.0
        return report

    def run_episode(self, env, executor, policy, task: str, seed: int, record: dict) -> dict:
        """One episode of ``policy`` on ``task`` at ``seed``, filling ``record`` as it goes (so a
        crash still leaves what happened before it)."""
        from vihe.sim.maniskill import sensors_off, task_spec, to_observation

        privileged = isinstance(policy, PrivilegedPolicy)
        observes = not privileged or policy.observes
        if privileged:
            record.update(policy.begin_episode(EpisodeContext(env, executor, task, seed)))
            if record.get("expert_success") is False:
                return record  # nothing to score on this seed; it does not count
        with nullcontext() if observes else sensors_off(env):
            env.reset(seed=seed)
        executor.reset()
        policy.reset()
        instruction = task_spec(task).instructions[0]
        t0 = time.perf_counter()
        moves, success, ended = [], False, False
        record["keyposes"] = trace = []  # one entry per decision, filled as it goes (a crash keeps them)
        for _ in range(self.max_keyframe_steps):
            obs = None
            if observes:
                obs = to_observation(env.unwrapped.get_obs(unflattened=True), env, executor.gripper > 0)
            action = policy.select_action(obs, instruction)
            if action is None:  # the policy has nothing more to do: let the scene settle, then score
                with sensors_off(env):
                    success, ended = executor.wait_for_success(), True
                break
            with sensors_off(env):  # no rendering while the arm moves
                moves.append(executor.execute(action.pose, action.gripper_open, action.collision_avoidance))
            trace.append(keypose_entry(action, moves[-1], executor.task_metrics()))
            if executor.success():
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
            task_metrics=executor.task_metrics(),
        )
        if privileged:
            record.update(policy.episode_info())
        return record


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
