"""Keypose execution on the simulated Panda: plan, move, correct the remaining error, then grip.

* collision avoidance on: mplib RRTConnect to the keypose;
* off: a direct move: by default a true straight line, inverse kinematics every ``step_m``
  metres / ``step_deg`` degrees along the segment, each solution seeded by the previous one
  (mplib's screw planner ended 1-16 mm off target on long moves); ``direct_move="joint"``
  interpolates in joint space to the IK solution instead (better for PlugCharger);
* every path is time-parameterised by mplib's TOPP (TOPP-RA) under joint velocity and
  acceleration limits of ``speed`` rad/s and rad/s^2, one waypoint per control step: abrupt
  starts and stops make a held object slip in the fingers (PlugCharger's pins then jam);
* afterwards, up to ``corrections`` re-aims: the command is shifted by the remaining position
  error (the arm sags a few mm when it carries something, against 3 mm insertion clearance);
  the shift is kept as the load's sag offset and added to the following moves until the gripper
  opens, and every path starts from the last command, not from the sagging measured joints;
  with the fingers shut on nothing (a push) paths start from the measured joints instead: the
  last command may press into the pushed object, and a path from it drags the object along;
* then the gripper opens or closes.

Failures (no IK, no plan) are returned as a status, never raised, so an evaluation counts them.
The file is a little over 300 lines: the moves share the executor's state (last command, sag
offset, planner), and split apart they would pass it around.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from vihe.geometry.se3 import quat_angle, quat_normalize, quat_slerp, wxyz_to_xyzw, xyzw_to_wxyz
from vihe.sim.env_base import MoveResult

SHUT_FINGERS_M = 2e-3
"""Panda finger joints summing to less than this (metres) hold nothing: the fingers are shut."""


def _slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    return quat_slerp(torch.from_numpy(q0), torch.from_numpy(q1), t).numpy()


def _angle(q0: np.ndarray, q1: np.ndarray) -> float:
    """Geodesic angle (radians) between two xyzw quaternions, normalised first."""
    return float(quat_angle(quat_normalize(torch.from_numpy(q0)), quat_normalize(torch.from_numpy(q1))))


class KeyposeExecutor:
    """Drives ``env`` (pd_joint_pos control, from :func:`vihe.sim.maniskill.make_env`)."""

    OPEN, CLOSED = 1.0, -1.0
    """Gripper commands; a task may close with less than ``CLOSED`` (``closing_command``):
    LiftPegUpright's expert holds the peg loosely so that it swings upright in the fingers."""

    def __init__(
        self,
        env,
        *,
        step_m: float = 0.005,
        step_deg: float = 1.0,
        corrections: int = 3,
        tolerance_m: float = 1e-3,
        settle_steps: int = 5,
        gripper_steps: int = 6,
        direct_move: str = "cartesian",
        speed: float = 0.9,
        max_lag_m: float = 0.02,
        closing_command: float = -1.0,
    ) -> None:
        import mplib

        self.env, self.base = env, env.unwrapped
        agent = self.base.agent
        robot = agent.robot
        urdf = str(getattr(agent, "planning_urdf_path", agent.urdf_path))  # the stock file, not the low-poly one
        self.planner = mplib.Planner(
            urdf=urdf,
            srdf=urdf.replace(".urdf", ".srdf"),
            user_link_names=[link.get_name() for link in robot.get_links()],
            user_joint_names=[j.get_name() for j in robot.get_active_joints()],
            move_group="panda_hand_tcp",
        )
        base_pose = robot.pose
        self.planner.set_base_pose(np.hstack([base_pose.p[0].cpu().numpy(), base_pose.q[0].cpu().numpy()]))
        if not speed > 0:
            raise ValueError(f"speed: expected a positive joint speed limit in rad/s, got {speed}")
        self.planner.joint_vel_limits = np.full(7, float(speed))
        self.planner.joint_acc_limits = np.full(7, float(speed))
        self.step_m, self.step_rad = step_m, np.radians(step_deg)
        self.corrections, self.tolerance = corrections, tolerance_m
        self.settle_steps, self.gripper_steps = settle_steps, gripper_steps
        self.max_lag_m = max_lag_m
        if not -1.0 <= closing_command < 1.0:
            raise ValueError(f"closing_command: expected a gripper command in [-1, 1), got {closing_command}")
        self.closing_command = float(closing_command)
        self.reset()
        self.last_info: dict = {}
        self.planning_s = 0.0
        self.on_step = None  # called after every control step (video recording)
        if direct_move not in ("cartesian", "joint"):
            raise ValueError(f"direct_move: expected 'cartesian' or 'joint', got {direct_move!r}")
        self.direct_move = direct_move

    # -- state
    @property
    def closed(self) -> bool:
        return self.gripper != self.OPEN

    @property
    def robot(self):
        # Never cached: tasks that rebuild their scene on reset (PegInsertionSide) make a new robot.
        return self.base.agent.robot

    def qpos(self) -> np.ndarray:
        return self.robot.get_qpos()[0].cpu().numpy().astype(np.float64)

    def forward_kinematics(self, arm_q: np.ndarray) -> np.ndarray:
        """(7,) arm joint positions -> the TCP pose they put the hand at (world, xyz + xyzw)."""
        import sapien

        model = self.planner.pinocchio_model
        full = np.zeros(len(self.planner.user_joint_names))
        full[:7] = np.asarray(arm_q, dtype=np.float64)[:7]
        model.compute_forward_kinematics(full)
        local = np.asarray(model.get_link_pose(self.planner.move_group_link_id)).reshape(-1)
        base = self.robot.pose
        world = sapien.Pose(base.p[0].cpu().numpy(), base.q[0].cpu().numpy()) * sapien.Pose(local[:3], local[3:])
        return np.concatenate([world.p, wxyz_to_xyzw(np.asarray(world.q, dtype=np.float64))])  # w >= 0, as tcp_pose

    def tcp(self) -> np.ndarray:
        from vihe.sim.maniskill import tcp_pose

        return tcp_pose(self.env)

    def reset(self) -> None:
        self.gripper = self.OPEN
        self.command = None  # the arm joint targets last sent (None: use the measured joints)
        self.offset = np.zeros(3)  # learned sag of the current load (m): added to every aim

    def start_configuration(self) -> np.ndarray:
        """Where a new path starts: the last command, unless contact left the arm far from it or
        the fingers are shut on nothing.

        Starting from the measured joints would drop the command by the sag the corrections
        compensated (a held peg then sinks 3-6 mm and hits the rim of its hole). Shut fingers
        carry no load; their last command may press into an object (a push from above), and a
        path from it would drag the object along: they start where the arm is, as ManiSkill's
        expert plans. The offset stays: at a press the corrections deepen it by the error, and
        StackPyramid's drag of cube A needs that (oracle 0.95 with it, 0.85 without)."""
        measured = self.qpos()
        if self.fingers_shut(measured):
            self.command = None
        if self.command is None:
            return measured
        if np.linalg.norm(self.forward_kinematics(self.command)[:3] - self.tcp()[:3]) > self.max_lag_m:
            self.command, self.offset = None, np.zeros(3)  # blocked by contact: start afresh
            return measured
        q = measured.copy()
        q[:7] = self.command
        return q

    def _aim(self, pose: np.ndarray) -> np.ndarray:
        aim = np.array(pose, dtype=np.float64)
        aim[:3] += self.offset
        return aim

    def _step(self, arm_q: np.ndarray) -> None:
        self.command = np.asarray(arm_q, dtype=np.float64)[:7].copy()
        _, _, _, _, info = self.env.step(np.hstack([self.command, self.gripper]))
        self.last_info = info
        if self.on_step is not None:
            self.on_step()

    def _ik(self, pose_xyzw: np.ndarray, seed_q: np.ndarray, restarts: int = 1):
        goal = np.concatenate([pose_xyzw[:3], xyzw_to_wxyz(pose_xyzw[3:])])
        goal = self.planner.transform_goal_to_wrt_base(goal)
        status, results = self.planner.IK(goal, seed_q.copy(), n_init_qpos=restarts, threshold=1e-4)
        if status != "Success" or not results:
            return None
        return min(results, key=lambda q: np.linalg.norm(q[:7] - seed_q[:7]))

    def _ik_or_restart(self, pose_xyzw: np.ndarray, seed_q: np.ndarray):
        """IK seeded by ``seed_q``, then from 20 random starts if that fails."""
        sol = self._ik(pose_xyzw, seed_q)
        return sol if sol is not None else self._ik(pose_xyzw, seed_q, restarts=20)

    # -- moves (``target`` is already the aim: the keypose plus the sag offset)
    def move_straight(self, target: np.ndarray) -> tuple[str, int]:
        t0 = time.perf_counter()
        q = self.start_configuration()
        start = self.forward_kinematics(q)
        dist = np.linalg.norm(target[:3] - start[:3])
        n = max(1, int(np.ceil(max(dist / self.step_m, _angle(start[3:], target[3:]) / self.step_rad))))
        path = [q[:7]]
        for i in range(1, n + 1):
            t = i / n
            pose = np.concatenate([start[:3] + t * (target[:3] - start[:3]), _slerp(start[3:], target[3:], t)])
            sol = self._ik_or_restart(pose, q)
            if sol is None:
                self.planning_s += time.perf_counter() - t0
                return "ik_failed", 0
            q = np.asarray(sol)
            path.append(q[:7])
        timed = self.time_parameterise(np.vstack(path))
        self.planning_s += time.perf_counter() - t0
        return "ok", self._follow(timed)

    def move_joint(self, target: np.ndarray) -> tuple[str, int]:
        """IK at the target, then a straight line in joint space (what the plug needs: its recorded
        final pose is pushed off-axis by contact, and a Cartesian line jams)."""
        t0 = time.perf_counter()
        q0 = self.start_configuration()
        sol = self._ik_or_restart(target, q0)
        if sol is None:
            self.planning_s += time.perf_counter() - t0
            return "ik_failed", 0
        sol = np.asarray(sol)[:7]
        n = max(1, int(np.ceil(np.abs(sol - q0[:7]).max() / np.radians(1.0))))
        timed = self.time_parameterise(q0[:7] + (sol - q0[:7]) * np.linspace(0, 1, n + 1)[:, None])
        self.planning_s += time.perf_counter() - t0
        return "ok", self._follow(timed)

    def move_rrt(self, target: np.ndarray) -> tuple[str, int]:
        t0 = time.perf_counter()
        goal = np.concatenate([target[:3], xyzw_to_wxyz(target[3:])])
        result = self.planner.plan_qpos_to_pose(
            goal, self.start_configuration(), time_step=self.base.control_timestep, wrt_world=True
        )
        self.planning_s += time.perf_counter() - t0
        if result.get("status") != "Success":
            return "plan_failed", 0
        return "ok", self._follow(result["position"])

    def time_parameterise(self, path: np.ndarray) -> np.ndarray:
        """(N, 7) joint waypoints -> (M, 7) joint targets, one per control step, under the
        velocity/acceleration limits (TOPP-RA through mplib)."""
        keep = np.concatenate([[True], np.abs(np.diff(path, axis=0)).max(axis=1) > 1e-6])
        path = path[keep]
        if len(path) < 2:
            return path
        try:
            _, positions, *_ = self.planner.TOPP(path, step=self.base.control_timestep)
        except RuntimeError:  # TOPP-RA found no profile: fall back to the raw waypoints
            return path[1:]
        return positions[1:] if len(positions) > 1 else path[1:]

    def _follow(self, positions: np.ndarray) -> int:
        if len(positions) == 0:  # the planner's path from a command already at the aim: no move
            return 0
        for q in positions:
            self._step(q)
        for _ in range(self.settle_steps):
            self._step(positions[-1])
        return len(positions) + self.settle_steps

    def fingers_shut(self, qpos: np.ndarray | None = None) -> bool:
        """The gripper is closed on nothing (pushing, pressing, or a missed grasp); ``qpos``: the
        measured joints if already read."""
        qpos = self.qpos() if qpos is None else qpos
        return self.closed and float(qpos[7:9].sum()) < SHUT_FINGERS_M

    def correct(self, target: np.ndarray) -> int:
        """Re-aim at ``target``, shifting the command by the remaining position error; the total
        shift is kept as the sag offset of the load for the moves that follow."""
        steps = 0
        for _ in range(self.corrections):
            err = target[:3] - self.tcp()[:3]
            if np.linalg.norm(err) < self.tolerance or np.linalg.norm(self.offset + err) > self.max_lag_m:
                break
            self.offset = self.offset + err
            sol = self._ik(self._aim(target), self.start_configuration())
            if sol is None:
                break
            for _ in range(self.settle_steps):
                self._step(np.asarray(sol))
            steps += self.settle_steps
        return steps

    def set_gripper(self, open_: bool) -> int:
        want = self.OPEN if open_ else self.closing_command
        if want == self.gripper:
            return 0
        self.gripper = want
        hold = self.start_configuration()
        if open_:
            self.offset = np.zeros(3)  # the load is gone, and with it the sag
        for _ in range(self.gripper_steps):
            self._step(hold)
        return self.gripper_steps

    def execute(self, pose: np.ndarray, gripper_open: bool, collision_avoidance: bool) -> MoveResult:
        """Move to ``pose`` (xyz + xyzw), correct, then set the gripper."""
        pose = np.asarray(pose, dtype=np.float64)
        self.planning_s = 0.0
        status, steps = "ok", 0
        if np.linalg.norm(pose[:3] - self.tcp()[:3]) >= 1e-3 or _angle(pose[3:], self.tcp()[3:]) > np.radians(0.5):
            direct = self.move_straight if self.direct_move == "cartesian" else self.move_joint
            aim = self._aim(pose)
            status, steps = self.move_rrt(aim) if collision_avoidance else direct(aim)
            if status == "plan_failed":  # no collision-free plan: try the direct move
                status, steps = direct(aim)
            if status == "ok":
                steps += self.correct(pose)
        planning_ms = self.planning_s * 1e3
        steps += self.set_gripper(gripper_open)
        achieved = self.tcp()
        return MoveResult(
            status,
            planning_ms,
            steps,
            float(np.linalg.norm(achieved[:3] - pose[:3]) * 1e3),
            float(np.degrees(_angle(achieved[3:], pose[3:]))),
        )

    def wait_for_success(self, max_steps: int = 20) -> bool:
        """Hold the arm still for up to ``max_steps`` control steps (1 s at ManiSkill's 20 Hz) until
        the task reports success: a released ball is still rolling in PlaceSphere's bin when the
        last keyframe ends, and the task wants it at rest."""
        for _ in range(max_steps):
            if self.success():
                return True
            self._step(self.start_configuration()[:7])
        return self.success()

    def success(self) -> bool:
        info = self.base.evaluate()
        value = info.get("success", False)
        return bool(value.any()) if hasattr(value, "any") else bool(value)

    def task_metrics(self) -> dict[str, float | list[float]]:
        """The task's own evaluation of the scene now (``env.evaluate()``: e.g. PlugCharger's
        ``obj_to_goal_dist`` in m and ``obj_to_goal_angle`` in rad), JSON-ready: booleans and
        numbers as floats, vectors of up to 3 values as lists; larger entries are left out. It says
        how near a failed episode came, which the success flag alone does not."""
        metrics: dict[str, float | list[float]] = {}
        for key, value in self.base.evaluate().items():
            array = np.asarray(value.cpu() if hasattr(value, "cpu") else value, dtype=np.float64).reshape(-1)
            if array.size == 1:
                metrics[key] = round(float(array[0]), 5)
            elif array.size <= 3:
                metrics[key] = [round(float(v), 5) for v in array]
        return metrics
