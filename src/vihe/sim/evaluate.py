"""Closed-loop evaluation: success rates per task for the oracle (expert keyframes replayed
through the executor) or a trained policy (its predicted keyposes through the same executor)."""

from __future__ import annotations

import time

import numpy as np

from vihe.errors import ConfigError

MAX_KEYFRAME_STEPS = 25


ORACLE_FRAMES = ("object", "tcp")
"""How the oracle replays a keyframe at which the gripper holds the task's object: ``object``
puts the object where the expert had it (the TCP target follows from the in-hand transform
measured at that moment), ``tcp`` sends the expert's TCP pose verbatim."""


def held_object_target(expert_object: np.ndarray, tcp: np.ndarray, held: np.ndarray) -> np.ndarray:
    """The TCP pose that puts a held object at ``expert_object``: ``expert_object @ (tcp^-1 @ held)^-1``.

    ``tcp`` and ``held`` are the gripper's and the object's poses now; all (7,) world poses,
    xyz + xyzw. Both insertion experts aim this way: they compute their pre-insert and insert
    poses from the held object's measured pose, so the same TCP keyframe replayed with the object
    sitting a degree differently in the hand (a grasp can settle in two ways) misses the hole.
    """
    import torch

    from vihe.geometry.se3 import compose_poses, invert_pose

    t = {
        k: torch.as_tensor(np.asarray(v, dtype=np.float64))
        for k, v in (("expert", expert_object), ("tcp", tcp), ("held", held))
    }
    in_hand = compose_poses(invert_pose(t["tcp"]), t["held"])
    target = compose_poses(t["expert"], invert_pose(in_hand)).numpy()
    return np.concatenate([target[:3], target[3:] if target[6] >= 0 else -target[3:]])


def _run_oracle_episode(env, executor, task: str, seed: int, frame: str = "object", record: dict | None = None) -> dict:
    """Replay the expert's keyframes of ``seed``; fills ``record`` as it goes, so an exception
    after the expert ran still leaves ``expert_success`` in it (the episode then counts as failed)."""
    from vihe.sim.demos import demonstration_keyframes, record_expert
    from vihe.sim.maniskill import is_grasping, object_pose, sensors_off, task_spec

    record = {"seed": seed} if record is None else record
    trajectory = record_expert(env, task, seed)
    record["expert_success"] = trajectory.success
    if not trajectory.success:
        return record
    keyframes, labels = demonstration_keyframes(trajectory)
    keyposes = trajectory.keyposes(keyframes)
    held = task_spec(task).held_objects if frame == "object" else ()
    expert_objects = []  # where the expert had each carried object at each keyframe
    for k in keyframes if held else ():
        env.unwrapped.set_state_dict(trajectory.states[k])
        expert_objects.append({name: object_pose(env, name) for name in held})
    with sensors_off(env):  # the oracle needs no images
        env.reset(seed=seed)
        executor.reset()
        t0 = time.perf_counter()
        moves, object_keyframes = [], 0
        for i, k in enumerate(keyframes):
            target, closed = keyposes[k], trajectory.gripper_open[k] < 0.5
            carried = [n for n in held if executor.closed and is_grasping(env, n)]
            if closed and carried:
                name = carried[0]
                target = held_object_target(expert_objects[i][name], executor.tcp(), object_pose(env, name))
                object_keyframes += 1
            moves.append(executor.execute(target, not closed, labels[max(k - 1, 0)] < 0.5))
        success = executor.wait_for_success()  # objects may still be settling after the last keyframe
    record.update(
        success=success,
        keyframes=len(keyframes),
        object_keyframes=object_keyframes,
        seconds=round(time.perf_counter() - t0, 3),
        failures=sum(m.status != "ok" for m in moves),
        failed_moves=[m.status for m in moves if m.status != "ok"],
        planning_ms=round(float(np.mean([m.planning_ms for m in moves])), 2),
    )
    return record


def _run_policy_episode(env, executor, policy, task: str, seed: int, max_steps: int = MAX_KEYFRAME_STEPS) -> dict:
    from vihe.sim.maniskill import sensors_off, task_spec, to_observation

    env.reset(seed=seed)
    executor.reset()
    policy.reset()
    instruction = task_spec(task).instructions[0]
    t0 = time.perf_counter()
    failures = 0
    success = False
    for step in range(max_steps):
        obs = to_observation(env.unwrapped.get_obs(unflattened=True), env, executor.gripper > 0)
        action = policy.select_action(obs, instruction)
        with sensors_off(env):  # no rendering while the arm moves
            move = executor.execute(action.pose, action.gripper_open, action.collision_avoidance)
        failures += move.status != "ok"
        if executor.success():
            success = True
            break
    return {
        "seed": seed,
        "success": success,
        "keyframe_steps": step + 1,
        "failures": failures,
        "timed_out": not success,
        "seconds": round(time.perf_counter() - t0, 3),
    }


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
        from pathlib import Path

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


def evaluate(
    policy_name,
    tasks: list[str],
    episodes: int,
    seed: int = 0,
    image_size: int = 128,
    device: str | None = None,
    progress: bool = True,
    video_dir: str | None = None,
    max_keyframe_steps: int = MAX_KEYFRAME_STEPS,
    overrides: list[str] | None = None,
    oracle_frame: str = "object",
) -> dict:
    """``policy_name``: ``"oracle"``, a name :func:`vihe.policies.factory.make_policy` resolves,
    or a policy object. Returns the JSON report; with
    ``video_dir``, one video per episode in ``video_dir/<task>/seed<S>.mp4``. A policy episode
    ends at success or after ``max_keyframe_steps`` predicted keyposes. ``overrides``: config
    ``key=value`` changes for acting (e.g. ``inference_stages=1``); ``oracle_frame``: one of
    :data:`ORACLE_FRAMES`."""
    if max_keyframe_steps < 1:
        raise ConfigError(f"max_keyframe_steps: expected >= 1, got {max_keyframe_steps}")
    if oracle_frame not in ORACLE_FRAMES:
        raise ConfigError(f"oracle_frame: expected one of {', '.join(ORACLE_FRAMES)}, got {oracle_frame!r}")
    from tqdm import tqdm

    from vihe.sim.executor import KeyposeExecutor
    from vihe.sim.maniskill import _import_maniskill, make_env, task_spec

    for task in tasks:
        task_spec(task)
    _import_maniskill()

    policy = None
    if not isinstance(policy_name, str):  # a policy object (anything with the Policy interface)
        policy, policy_name = policy_name, type(policy_name).__name__
    elif policy_name != "oracle":
        from vihe.policies.factory import make_policy

        policy = make_policy(policy_name, device=device, overrides=overrides)
    report = {
        "policy": policy_name,
        "seed": seed,
        "max_keyframe_steps": max_keyframe_steps,
        "overrides": list(overrides or []),
        "tasks": {},
    }
    if policy is None:
        report["oracle_frame"] = oracle_frame
    for task in tasks:
        extra = (
            {"render_mode": "rgb_array", "human_render_camera_configs": {"width": 256, "height": 256}}
            if video_dir
            else {}
        )
        env = make_env(task, image_size=image_size, **extra)
        spec = task_spec(task)
        executor = KeyposeExecutor(
            env, direct_move=spec.direct_move, speed=spec.joint_speed, closing_command=spec.closing_command
        )
        recorder = VideoRecorder(env) if video_dir else None
        executor.on_step = recorder  # frames only while the executor moves the arm
        records = []
        for s in tqdm(range(seed, seed + episodes), desc=f"eval {task}", unit="episode", disable=not progress):
            record = {"seed": s}
            try:
                if policy is None:
                    _run_oracle_episode(env, executor, task, s, oracle_frame, record)
                else:
                    record.update(_run_policy_episode(env, executor, policy, task, s, max_keyframe_steps))
            except Exception as exc:  # noqa: BLE001 - a crash is a failed episode, never the end of the run
                record.update(success=False, error=f"{type(exc).__name__}: {exc}")
            records.append(record)
            if recorder is not None:
                records[-1]["video"] = recorder.save(f"{video_dir}/{task}/seed{s}")
        env.close()
        # Every started episode counts; the oracle's denominator is the seeds its expert solved
        # (one that crashes after the expert succeeded is a failure, not left out).
        counted = [r for r in records if policy is not None or r.get("expert_success")]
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
        if policy is None:
            entry["expert_success"] = float(np.mean([bool(r.get("expert_success")) for r in records]))
        report["tasks"][task] = entry
    report["mean"] = float(np.mean([t["success"] for t in report["tasks"].values()])) if report["tasks"] else 0.0
    return report


def failure_cause(record: dict) -> str | None:
    """Why an episode failed (None if it succeeded or its expert did not): ``error`` (it raised),
    the first failed move's status (``ik_failed``, ``plan_failed``), ``timeout`` (a policy used
    all its keyframe steps) or ``not_achieved`` (every move went through, the task is not done)."""
    if record.get("success") or record.get("expert_success") is False:
        return None
    if "error" in record:
        return "error"
    if record.get("failed_moves"):
        return record["failed_moves"][0]
    if record.get("timed_out"):
        return "timeout"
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
