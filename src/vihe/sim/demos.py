"""Expert demonstrations from ManiSkill's motion-planning solutions, recorded cheaply.

The expert runs with sensor rendering off (the env's observation mode is switched to state while
it acts); every control step records the arm joints, the TCP pose, the gripper command and the
simulator state. Keyframes are then found on the whole trajectory (the RLBench heuristic), and
observations are rendered only at the frames training needs, by restoring their saved states.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from vihe.data.keyframes import command_stops, discover_keyframes, merge_keyframes
from vihe.errors import ConfigError
from vihe.geometry.se3 import wxyz_to_xyzw
from vihe.sim.executor import SHUT_FINGERS_M
from vihe.sim.maniskill import _np, sensors_off, tcp_pose

EXPERTS = {
    "PickCube-v1": "solvePickCube",
    "StackCube-v1": "solveStackCube",
    "PushCube-v1": "solvePushCube",
    "PullCube-v1": "solvePullCube",
    "PullCubeTool-v1": "solvePullCubeTool",
    "LiftPegUpright-v1": "solveLiftPegUpright",
    "PlaceSphere-v1": "solvePlaceSphere",
    "StackPyramid-v1": "solveStackPyramid",
    "PegInsertionSide-v1": "solvePegInsertionSide",
    "PlugCharger-v1": "solvePlugCharger",
    # vihe's colour tasks point the attributes these solutions read at the chosen cube(s).
    "PickColorCube-v1": "solvePickCube",
    "PushColorCube-v1": "solvePushCube",
    "StackColorCube-v1": "solveStackCube",
}

MANISKILL_STOPPING_DELTA = 0.02
"""Joint-velocity tolerance of a stop for ManiSkill (0.1 adds keyframes mid-insertion, where the arm lags)."""

BLOCKED_M = 0.01
"""A keyframe whose commanded TCP is this far (metres) from the measured one was blocked by contact."""

PRESSING_M = 1e-3
"""A keyframe with the fingers shut on nothing whose commanded TCP is this far (metres) below the
measured one presses down on an object (StackPyramid's push of cube A)."""


@dataclass
class Trajectory:
    """One expert rollout: ``T + 1`` frames (the reset state, then one per control step)."""

    task: str
    seed: int
    success: bool
    seconds: float
    joint_positions: np.ndarray  # (T + 1, 7)
    joint_velocities: np.ndarray  # (T + 1, 7)
    finger_positions: np.ndarray  # (T + 1, 2)
    tcp_poses: np.ndarray  # (T + 1, 7) xyzw
    gripper_open: np.ndarray  # (T + 1,) the gripper command in force at each frame (1 open, 0 closed)
    states: list = field(default_factory=list, repr=False)  # simulator state dicts, one per frame
    commands: np.ndarray | None = None  # (T + 1, 7) arm joint targets in force (the reset joints first)
    command_tcp_poses: np.ndarray | None = None  # (T + 1, 7) where those targets put the TCP (xyzw)
    control_dt: float = 0.05  # seconds per control step

    @property
    def num_frames(self) -> int:
        return len(self.tcp_poses)

    def keyframes(self, stopping_delta: float = MANISKILL_STOPPING_DELTA, stopped_buffer: int = 4) -> list[int]:
        """RLBench's stops of the measured arm, plus the ends of the expert's planned motions
        (:func:`vihe.data.keyframes.command_stops`) where the arm did not come to rest."""
        found = discover_keyframes(self.gripper_open, self.joint_velocities, stopping_delta, stopped_buffer)
        if self.commands is None:
            return found
        return merge_keyframes(found, command_stops(self.commands, self.control_dt), stopped_buffer)

    def keyposes(self, keyframes: list[int], blocked_m: float = BLOCKED_M) -> np.ndarray:
        """``(T + 1, 7)`` TCP poses with each keyframe's replaced by its *commanded* pose where
        contact blocked the arm (commanded and measured more than ``blocked_m`` apart).

        Some experts act through contact: PullCube's and StackPyramid's press the closed fingers
        onto a cube (the command aims at the cube's centre, the arm stops on its top) and drag it;
        the measured pose of such a keyframe, replayed, arrives without pressing and drags nothing.
        The command is what the expert asked for. So is it where the shut fingers press down by
        only ``PRESSING_M`` (the friction that drags StackPyramid's cube A comes from those
        millimetres). Free moves (lag of a few mm) keep the measured pose.
        """
        poses = self.tcp_poses.copy()
        if self.command_tcp_poses is None:
            return poses
        for k in keyframes:
            lag = self.command_tcp_poses[k, :3] - self.tcp_poses[k, :3]
            pressing = (
                self.gripper_open[k] < 0.5 and self.finger_positions[k].sum() < SHUT_FINGERS_M and lag[2] < -PRESSING_M
            )
            if np.linalg.norm(lag) > blocked_m or pressing:
                poses[k] = self.command_tcp_poses[k]
        return poses


def _snapshot(env, frames: dict, gripper: float, command=None) -> None:
    import copy

    agent = env.unwrapped.agent
    qpos = agent.robot.get_qpos()[0].cpu().numpy()
    qvel = agent.robot.get_qvel()[0].cpu().numpy()
    frames["q"].append(qpos[:7])
    frames["dq"].append(qvel[:7])
    frames["fingers"].append(qpos[7:9])
    frames["tcp"].append(tcp_pose(env))
    frames["open"].append(gripper)
    frames["command"].append(qpos[:7] if command is None else np.asarray(command, dtype=np.float64)[:7])
    frames["state"].append(copy.deepcopy(env.unwrapped.get_state_dict()))


def command_tcp_poses(env, commands: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """``(T, 7)`` world TCP poses (xyzw) of arm joint targets ``(T, 7)``: the robot's kinematics."""
    import sapien

    agent = env.unwrapped.agent
    robot = agent.robot  # the robot now: tasks that rebuild their scene on reset make a new one
    names = [link.get_name() for link in robot.get_links()]
    tcp = names.index(agent.tcp.get_name())
    model = robot.create_pinocchio_model()
    base = robot.pose
    base = sapien.Pose(_np(base.p)[0], _np(base.q)[0])
    out = np.zeros((len(commands), 7))
    for i, (q, f) in enumerate(zip(commands, fingers)):
        model.compute_forward_kinematics(np.concatenate([q, f]).astype(np.float64))
        world = base * model.get_link_pose(tcp)
        out[i] = np.concatenate([world.p, wxyz_to_xyzw(np.asarray(world.q, dtype=np.float64))])
    out[:, 3:] *= np.where(out[:, 6:7] < 0, -1.0, 1.0)  # w >= 0, as tcp_pose
    return out


def record_expert(env, task: str, seed: int) -> Trajectory:
    """Run ManiSkill's expert solution of ``task`` on ``env`` (from :func:`make_env`) for ``seed``."""
    if task not in EXPERTS:
        raise ConfigError(f"no expert solution for task {task!r}; available: {', '.join(EXPERTS)}")
    from mani_skill.examples.motionplanning.panda import solutions

    from vihe.sim.recording import ExpertRecorder

    solve = getattr(solutions, EXPERTS[task])
    frames = {k: [] for k in ("q", "dq", "fingers", "tcp", "open", "command", "state")}
    t0 = time.perf_counter()
    with sensors_off(env):  # no sensor rendering while the expert acts
        # The solutions reset and step the env they are given: a recording wrapper around the
        # unwrapped env sees every step (and bypasses wrappers such as a time limit, as before).
        result = solve(ExpertRecorder(env.unwrapped, frames, _snapshot), seed=seed, debug=False, vis=False)
    seconds = time.perf_counter() - t0
    info = result[-1] if isinstance(result, tuple) and len(result) >= 5 and isinstance(result[-1], dict) else {}
    value = info.get("success", False)  # the expert returns env.step's tuple, or -1 when planning failed
    success = bool(np.asarray(value.cpu() if hasattr(value, "cpu") else value).any())
    commands = np.array(frames["command"])
    return Trajectory(
        task=task,
        seed=seed,
        success=success,
        seconds=seconds,
        joint_positions=np.array(frames["q"]),
        joint_velocities=np.array(frames["dq"]),
        finger_positions=np.array(frames["fingers"]),
        tcp_poses=np.array(frames["tcp"]),
        gripper_open=np.array(frames["open"]),
        states=frames["state"],
        commands=commands,
        command_tcp_poses=command_tcp_poses(env, commands, np.array(frames["fingers"])),
        control_dt=float(env.unwrapped.control_timestep),
    )


def render_frame(env, trajectory: Trajectory, frame: int):
    """The vihe Observation at ``frame``, rendered after restoring its simulator state."""
    from vihe.sim.maniskill import to_observation

    base = env.unwrapped
    base.set_state_dict(trajectory.states[frame])
    obs = base.get_obs(unflattened=True)
    return to_observation(obs, env, trajectory.gripper_open[frame])


def significant_keyframes(trajectory: Trajectory, keyframes: list[int], min_move: float = 1e-3) -> list[int]:
    """Drop keyframes that neither move the TCP by ``min_move`` metres from the previous kept one
    nor change the gripper (the arm at rest at the start, a close followed by a settle)."""
    kept: list[int] = []
    prev_pose, prev_open = trajectory.tcp_poses[0], trajectory.gripper_open[0]
    for k in keyframes:
        moved = np.linalg.norm(trajectory.tcp_poses[k, :3] - prev_pose[:3]) >= min_move
        turned = abs(float(np.dot(trajectory.tcp_poses[k, 3:], prev_pose[3:]))) < np.cos(np.radians(0.5) / 2)
        if moved or turned or trajectory.gripper_open[k] != prev_open or k == keyframes[-1]:
            kept.append(k)
            prev_pose, prev_open = trajectory.tcp_poses[k], trajectory.gripper_open[k]
    return kept


def demonstration_keyframes(trajectory: Trajectory) -> tuple[list[int], np.ndarray]:
    """The keyframes a demonstration keeps (discovered, then :func:`significant_keyframes`) and
    the per-frame collision labels of :func:`collision_labels`."""
    keyframes = significant_keyframes(trajectory, trajectory.keyframes())
    return keyframes, collision_labels(trajectory, keyframes)


def collision_labels(trajectory: Trajectory, keyframes: list[int]) -> np.ndarray:
    """Per-frame ``ignore_collisions`` (RLBench's convention, 1 = plan without collision checks).

    Rule "contact moves": the move into keyframe ``k`` (frames after the previous keyframe up to
    ``k``) ignores collisions when the gripper is closed during it (carrying or pushing: contact
    is the point) or when the gripper changes state at ``k`` (the approach of a grasp or a
    release ends in contact); every other move, a free move with the gripper open, avoids
    collisions. RVT reads the label of keyframe ``k`` at frame ``k - 1``.
    """
    ignore = np.zeros(trajectory.num_frames)
    start = 0
    for k in keyframes:
        segment = slice(start, k + 1)
        closed = (trajectory.gripper_open[segment] < 0.5).any()
        changes = (
            k + 1 < trajectory.num_frames
            and trajectory.gripper_open[min(k + 1, trajectory.num_frames - 1)] != trajectory.gripper_open[k]
        )
        changes = changes or trajectory.gripper_open[k] != trajectory.gripper_open[max(start - 1, 0)]
        ignore[segment] = 1.0 if (closed or changes) else 0.0
        start = k + 1
    return ignore
