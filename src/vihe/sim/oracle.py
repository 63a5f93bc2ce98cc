"""The oracle: a privileged policy that replays the expert's keyframes of the episode's seed.

It measures the executor, not learning: what success a perfect keyframe predictor gets through
our motion planning. It implements the policy interface (:class:`vihe.policies.base.PrivilegedPolicy`),
so the env runner treats it as any other policy; at the start of an episode it runs ManiSkill's
own motion-planning expert on the seed, and it needs no camera images.
"""

from __future__ import annotations

import numpy as np

from vihe.errors import ConfigError
from vihe.policies.base import Action, EpisodeContext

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

    from vihe.geometry.se3 import compose_poses, invert_pose, quat_normalize

    t = {
        k: torch.as_tensor(np.asarray(v, dtype=np.float64))
        for k, v in (("expert", expert_object), ("tcp", tcp), ("held", held))
    }
    in_hand = compose_poses(invert_pose(t["tcp"]), t["held"])
    target = compose_poses(t["expert"], invert_pose(in_hand))
    return torch.cat([target[:3], quat_normalize(target[3:])]).numpy()


class OraclePolicy:
    """The expert's keyposes of the seed, one per decision; ``None`` once they are all sent.

    Args:
        frame: one of :data:`ORACLE_FRAMES`.
    """

    observes = False  # it reads the simulator, not the cameras: the runner renders nothing

    def __init__(self, frame: str = "object") -> None:
        if frame not in ORACLE_FRAMES:
            raise ConfigError(f"oracle frame: expected one of {', '.join(ORACLE_FRAMES)}, got {frame!r}")
        self.frame = frame
        self.name = "oracle"
        self._context: EpisodeContext | None = None
        self._plan: list[tuple[np.ndarray, bool, bool, dict]] = []
        self._step = 0
        self.object_keyframes = 0

    def begin_episode(self, context: EpisodeContext) -> dict:
        """Run the expert on ``context.seed`` and keep its keyframes; returns what the episode's
        record should say about it (``expert_success``; when False, the seed does not count)."""
        from vihe.sim.demos import demonstration_keyframes, record_expert
        from vihe.sim.maniskill import object_pose, task_spec

        self._context, self._plan = context, []
        trajectory = record_expert(context.env, context.task, context.seed)
        if not trajectory.success:
            return {"expert_success": False}
        keyframes, labels = demonstration_keyframes(trajectory)
        keyposes = trajectory.keyposes(keyframes)
        held = task_spec(context.task).held_objects if self.frame == "object" else ()
        for k in keyframes:
            objects = {}
            if held:  # where the expert had each carried object at this keyframe
                context.env.unwrapped.set_state_dict(trajectory.states[k])
                objects = {name: object_pose(context.env, name) for name in held}
            gripper_open = bool(trajectory.gripper_open[k] >= 0.5)
            self._plan.append((keyposes[k], gripper_open, bool(labels[max(k - 1, 0)] < 0.5), objects))
        return {"expert_success": True, "keyframes": len(keyframes)}

    def reset(self) -> None:
        self._step, self.object_keyframes = 0, 0

    def select_action(self, observation, instruction: str) -> Action | None:
        return self.predict(observation, instruction)

    def predict(self, observation, instruction: str, step: int | None = None) -> Action | None:
        """The next expert keypose (a held object's keyframe aimed through the object, see
        :func:`held_object_target`); ``None`` when the expert's keyframes are all sent."""
        from vihe.sim.maniskill import is_grasping, object_pose

        if self._context is None:
            raise RuntimeError("OraclePolicy: begin_episode(context) must come first (it knows only its seed)")
        i = self._step if step is None else step
        if i >= len(self._plan):
            return None
        self._step = i + 1
        target, gripper_open, collision_avoidance, objects = self._plan[i]
        env, executor = self._context.env, self._context.executor
        carried = [n for n in objects if executor.closed and is_grasping(env, n)]
        if not gripper_open and carried:
            target = held_object_target(objects[carried[0]], executor.tcp(), object_pose(env, carried[0]))
            self.object_keyframes += 1
        return Action(np.asarray(target, dtype=np.float64), gripper_open, collision_avoidance)

    def episode_info(self) -> dict:
        """Extra fields for the episode's record."""
        return {"object_keyframes": self.object_keyframes}
