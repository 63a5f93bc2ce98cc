"""ManiSkill3 tasks observed like RLBench: 4 fixed RGB-D cameras + the wrist camera, as vihe Observations.

Requires the ``sim`` extra (``pip install 'vihe[sim]'``); on a machine without a Vulkan device
run ``scripts/fetch_vulkan.sh`` once (:func:`vihe.sim.vulkan.ensure_vulkan` then uses it).

Conventions at this boundary: SAPIEN quaternions are ``wxyz`` and are converted to ``xyzw``;
ManiSkill's ``extrinsic_cv`` is world-to-camera (OpenCV axes), inverted into our camera-to-world
extrinsics; depth images are millimetres (int16, 0 = no reading) and become metres with NaN.
"""

from __future__ import annotations

import logging
import warnings
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from vihe.data.observation import CameraObservation, Observation
from vihe.errors import ConfigError, VIHEError
from vihe.geometry.cameras import PinholeCamera
from vihe.geometry.se3 import wxyz_to_xyzw
from vihe.sim.variations import PICK_COLOR_CUBE, PUSH_COLOR_CUBE, STACK_COLOR_CUBE, Variation, variation_of_seed

# (eye, target) of the fixed cameras in the ManiSkill table frame (table top at z = 0, robot base
# at x = -0.615 facing +x): like RLBench's front, left/right shoulder and overhead cameras.
FIXED_CAMERAS = {
    "front": ((0.75, 0.0, 0.55), (0.0, 0.0, 0.05)),
    "left_shoulder": ((-0.35, 0.55, 0.65), (0.05, 0.0, 0.05)),
    "right_shoulder": ((-0.35, -0.55, 0.65), (0.05, 0.0, 0.05)),
    "overhead": ((0.05, 0.0, 0.95), (0.0, 0.0, 0.0)),
}
WRIST_CAMERA = "hand_camera"
CAMERAS = (*FIXED_CAMERAS, "wrist")
"""Camera names in vihe observations (the wrist camera is ManiSkill's ``hand_camera``)."""

WORKSPACE = (-0.45, -0.5, -0.05, 0.55, 0.5, 0.95)
"""Workspace cube of the ManiSkill tasks (metres, table frame)."""

SCENE_SETTINGS = {"workspace": list(WORKSPACE), "data.cameras": list(CAMERAS)}
"""Config settings every demonstration episode declares, so training on it needs no ``--set``."""


@dataclass(frozen=True)
class TaskSpec:
    """A task and how the keypose executor drives it there.

    ``direct_move``: how a move without collision avoidance goes (``"cartesian"`` straight line,
    or ``"joint"``: PlugCharger's recorded final pose is pushed off-axis by contact, and a
    Cartesian line at it jams); ``joint_speed``: joint velocity/acceleration limit (rad/s, rad/s^2),
    the one ManiSkill's expert solution of the task uses; ``held_objects``: the env attributes of
    the objects the gripper may carry (StackPyramid carries two in turn), whose poses the oracle
    replays while one is held; ``goal``: the env attribute of the task's goal marker, if it has
    one (shown to the cameras); ``closing_command``: the gripper command the expert closes with
    (-1 fully; LiftPegUpright's -0.6 holds the peg loosely enough to swing upright).

    ``manipulated``: the env attributes of the objects the task moves, where the gripper holds
    none of ``held_objects`` (PushCube's cube; default: ``held_objects``); ``receiver``: the env
    attribute of the object that receives them, where it is not ``goal`` (StackCube's bottom
    cube). Both are what ``--perturb object_color`` / ``receiver_color`` / ``physics`` change.

    ``instructions``: the wordings of a task with one variation (the first is its instruction);
    ``variations``: a task's variations instead (:class:`~vihe.sim.variations.Variation`), the
    episode's drawn from its seed. :attr:`task_variations` gives either as variations.
    """

    env_id: str
    instructions: tuple[str, ...] = ()
    direct_move: str = "cartesian"
    joint_speed: float = 0.9
    held_objects: tuple[str, ...] = ()
    goal: str | None = None
    closing_command: float = -1.0
    variations: tuple[Variation, ...] = ()
    manipulated: tuple[str, ...] = ()
    receiver: str | None = None

    def __post_init__(self) -> None:
        if bool(self.instructions) == bool(self.variations):
            raise ConfigError(f"task {self.env_id}: give either instructions or variations, not both nor neither")

    @property
    def task_variations(self) -> tuple[Variation, ...]:
        """The task's variations; a task with plain ``instructions`` has one, with no held-out wordings."""
        if self.variations:
            return self.variations
        return (Variation(self.instructions[0], tuple(self.instructions[1:])),)

    @property
    def manipulated_objects(self) -> tuple[str, ...]:
        """The env attributes of the objects the task moves (:attr:`manipulated`, else :attr:`held_objects`)."""
        return self.manipulated or self.held_objects

    @property
    def receiver_object(self) -> str | None:
        """The env attribute of the receiving object or goal (:attr:`receiver`, else :attr:`goal`), if any."""
        return self.receiver or self.goal

    def variation_of(self, seed: int) -> int:
        """The variation number of the episode of ``seed`` (0 for a task with one)."""
        return variation_of_seed(seed, len(self.task_variations))


TASKS = {
    "PickCube-v1": TaskSpec(
        "PickCube-v1",
        ("pick up the red cube and move it to the green target",),
        held_objects=("cube",),
        goal="goal_site",
    ),
    "StackCube-v1": TaskSpec(
        "StackCube-v1", ("stack the red cube on top of the green cube",), held_objects=("cubeA",), receiver="cubeB"
    ),
    "PushCube-v1": TaskSpec(
        "PushCube-v1", ("push the cube to the target region",), goal="goal_region", manipulated=("obj",)
    ),
    "PullCube-v1": TaskSpec(
        "PullCube-v1", ("pull the blue cube back onto the target region",), goal="goal_region", manipulated=("obj",)
    ),
    "PullCubeTool-v1": TaskSpec(
        "PullCubeTool-v1",
        ("use the red L-shaped tool to pull the blue cube towards the robot",),
        joint_speed=0.75,
        held_objects=("l_shape_tool",),
    ),
    "LiftPegUpright-v1": TaskSpec(
        "LiftPegUpright-v1",
        ("lift the peg and stand it upright on the table",),
        joint_speed=0.75,
        closing_command=-0.6,
        manipulated=("peg",),
    ),
    # The sphere turns freely in the fingers, so its pose says nothing about where the hand
    # should be: the oracle replays PlaceSphere's TCP poses as recorded.
    "PlaceSphere-v1": TaskSpec(
        "PlaceSphere-v1", ("place the blue ball into the bin",), goal="bin", manipulated=("obj",)
    ),
    "StackPyramid-v1": TaskSpec(
        "StackPyramid-v1",
        ("stack the cubes into a pyramid: the red cube beside the green one, the blue cube on top of both",),
        held_objects=("cubeA", "cubeC"),
        receiver="cubeB",
    ),
    "PegInsertionSide-v1": TaskSpec(
        "PegInsertionSide-v1",
        ("insert the peg into the hole in the box",),
        joint_speed=0.75,
        held_objects=("peg",),
        receiver="box",
    ),
    "PlugCharger-v1": TaskSpec(
        "PlugCharger-v1",
        ("plug the charger into the receptacle",),
        direct_move="joint",
        joint_speed=0.5,
        held_objects=("charger",),
        receiver="receptacle",
    ),
}
"""Every keyframe-style Panda task ManiSkill 3.0.1 has a motion-planning solution for. Its two
drawing tasks (DrawTriangle, DrawSVG) are left out: their solutions trace a continuous stroke,
which keyframes between stops cannot describe."""

COLOR_TASKS = {
    "PickColorCube-v1": TaskSpec(
        "PickColorCube-v1", variations=PICK_COLOR_CUBE, held_objects=("cube",), goal="goal_site"
    ),
    "PushColorCube-v1": TaskSpec("PushColorCube-v1", variations=PUSH_COLOR_CUBE, goal="target_strip"),
    "StackColorCube-v1": TaskSpec("StackColorCube-v1", variations=STACK_COLOR_CUBE, held_objects=("cubeA",)),
}
"""vihe's own tasks (:mod:`vihe.sim.color_tasks`): four cubes of four colours, the instruction
names the one to act on; variations per seed."""

SUITE = {**TASKS, **COLOR_TASKS}
"""Every task :func:`make_env` builds: :data:`TASKS` (the shipped policies' suite), then :data:`COLOR_TASKS`."""


@contextmanager
def sensors_off(env):
    """Within the block ``env`` steps and resets without rendering its cameras (state-only
    observations): the expert, the oracle and the arm's moves need no images."""
    base = env.unwrapped
    # ManiSkill 3.0.1 fixes the observation mode at construction and has no public switch; its
    # obs dispatch reads ``_obs_mode`` on every step, so flipping it (and restoring it) is the one
    # way to step without rendering. This is the only place vihe touches the private attribute.
    mode, base._obs_mode = base._obs_mode, "state_dict"
    try:
        yield
    finally:
        base._obs_mode = mode


def task_spec(name: str) -> TaskSpec:
    if name not in SUITE:
        raise ConfigError(f"unknown task {name!r}; available: {', '.join(SUITE)}")
    return SUITE[name]


KNOWN_HARMLESS_LOGS = (
    # The tasks that do not list the wrist-camera Panda still set it up: ManiSkill's table scene
    # initialises "panda_wristcam" itself (it is the Panda with a hand camera), and every vihe
    # figure was measured on it.
    "panda_wristcam is not in the task's list of supported robots",
    # A machine without CUDA renders on the CPU (lavapipe, or a CPU Vulkan device): what vihe
    # asks for there. Rendering is not disabled: a missing Vulkan driver fails with its own error.
    'Requested to use render device "sapien_cuda", but CUDA device was not found',
    # PushCube's and PullCube's goal markers are built without a pose and placed when each episode
    # starts; ManiSkill warns at every scene build, and vihe rebuilds the scene every episode.
    "No initial pose set for actor builder of goal_region,",
)
"""Starts of ManiSkill log messages that every vihe env prints on a CPU machine and that mean
nothing is wrong; :func:`_import_maniskill` drops them, every other message still shows."""


class _DropKnownHarmless(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(KNOWN_HARMLESS_LOGS)


def _import_maniskill():
    from vihe.sim.vulkan import ensure_vulkan

    ensure_vulkan()
    # SAPIEN looks for libvulkan.so.1 only in LD_LIBRARY_PATH and /usr/lib*; ensure_vulkan has
    # loaded the project's loader by absolute path (or the system has its own driver), so SAPIEN's
    # bundled loader, which it falls back to, finds the same driver: nothing to warn about.
    warnings.filterwarnings(
        "ignore", message="Failed to find system libvulkan", category=UserWarning, module=r"sapien\._vulkan_tricks"
    )
    try:
        import gymnasium  # noqa: F401
        import mani_skill.envs  # noqa: F401  (registers the tasks)
        from mani_skill.utils.logging_utils import logger

        import vihe.sim.color_tasks  # noqa: F401  (registers vihe's)
    except ImportError as exc:
        raise VIHEError(
            "simulation needs the sim extra: pip install 'vihe[sim]' (then scripts/fetch_vulkan.sh)"
        ) from exc
    if not any(isinstance(f, _DropKnownHarmless) for f in logger.filters):
        logger.addFilter(_DropKnownHarmless())


def make_env(
    task: str, image_size: int = 128, control_mode: str = "pd_joint_pos", lowpoly_robot: bool = True, **kwargs
):
    """A ManiSkill env of ``task`` with our camera rig (4 fixed cameras + the wrist camera), its goal
    markers visible to every camera (ManiSkill hides PickCube's from the sensors).

    The scene is built with the perturbation the env's ``vihe_perturbation`` holds at that moment
    (:mod:`vihe.sim.perturb_maniskill`; ``None`` by default: the task as ManiSkill has it).

    ``lowpoly_robot`` draws the arm with its collision meshes (:mod:`vihe.sim.assets`), about 10x
    faster to render in software, in this env only (ManiSkill's classes are left as they are).
    """
    _import_maniskill()
    from mani_skill.agents.robots.panda.panda_wristcam import PandaWristCam

    from vihe.sim import perturb_maniskill
    from vihe.sim.assets import lowpoly_panda_wristcam

    agent_cls = lowpoly_panda_wristcam() if lowpoly_robot else PandaWristCam
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils import sapien_utils
    from mani_skill.utils.registration import REGISTERED_ENVS

    spec = task_spec(task)
    base = REGISTERED_ENVS[spec.env_id].cls

    def sensors(self):  # replaces the task's own cameras by the rig above (fov 1 rad)
        configs = []
        for name, (eye, target) in FIXED_CAMERAS.items():
            pose = sapien_utils.look_at(eye=eye, target=target)
            if self.vihe_perturbation is not None and self.vihe_perturbation.camera_pose is not None:
                pose = perturb_maniskill.moved_camera_pose(pose, *self.vihe_perturbation.camera_pose[name])
            configs.append(CameraConfig(name, pose, image_size, image_size, 1.0, 0.01, 10.0))
        return configs

    def load_scene(self, options):
        perturb_maniskill.size_cube(self)
        base._load_scene(self, options)
        # ManiSkill hides some goal markers (PickCube's green target) from the sensor cameras and
        # shows them only in its human render; the instruction names the goal, so a vision-only
        # policy must see it. Only visuals change: the markers have no collision, the success
        # rule reads poses.
        self._hidden_objects = []
        if self.vihe_perturbation is not None:
            perturb_maniskill.apply_to_scene(self, self.vihe_perturbation, spec)

    def load_lighting(self, options):
        base._load_lighting(self, options)
        if self.vihe_perturbation is not None:
            perturb_maniskill.apply_to_lights(self, self.vihe_perturbation)

    def load_agent(self, options, *args, **kwargs):
        # The tasks compare robot_uids with "panda_wristcam" (initial poses, supported robots), so
        # the name stays; while the agent is built it is our class, which ManiSkill's loader takes.
        uids, self.robot_uids = self.robot_uids, agent_cls
        try:
            base._load_agent(self, options, *args, **kwargs)
        finally:
            self.robot_uids = uids

    hooks = {
        "_default_sensor_configs": property(sensors),
        "_load_scene": load_scene,
        "_load_lighting": load_lighting,
        "_load_agent": load_agent,
        # The episode's perturbation (vihe.sim.perturb.EpisodePerturbation) the next scene build
        # makes, set by ManiSkillEnv before a reconfiguring reset; None: the task as it is.
        "vihe_perturbation": None,
    }
    cls = type(f"VIHE{base.__name__}", (base,), hooks)
    return cls(
        obs_mode="rgbd",
        control_mode=control_mode,
        robot_uids="panda_wristcam",
        sensor_configs={WRIST_CAMERA: {"width": image_size, "height": image_size}},
        **kwargs,
    )


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def tcp_pose(env) -> np.ndarray:
    """The gripper (TCP) pose ``[x, y, z, qx, qy, qz, qw]`` in the world frame."""
    pose = env.unwrapped.agent.tcp.pose
    return np.concatenate((_np(pose.p)[0], wxyz_to_xyzw(_np(pose.q)[0].astype(np.float64))))


def object_pose(env, name: str) -> np.ndarray:
    """The pose ``[x, y, z, qx, qy, qz, qw]`` (world) of the env's actor attribute ``name``."""
    pose = getattr(env.unwrapped, name).pose
    return np.concatenate((_np(pose.p)[0], wxyz_to_xyzw(_np(pose.q)[0].astype(np.float64))))


def is_grasping(env, name: str) -> bool:
    """Whether the gripper holds the env's actor ``name`` (ManiSkill's finger-contact test)."""
    base = env.unwrapped
    return bool(_np(base.agent.is_grasping(getattr(base, name))).any())


def to_observation(obs: dict, env, gripper_open: float) -> Observation:
    """A ManiSkill ``rgbd`` observation (batch of 1) as a vihe :class:`Observation`."""
    views = {}
    for uid, data in obs["sensor_data"].items():
        name = "wrist" if uid == WRIST_CAMERA else uid
        params = obs["sensor_param"][uid]
        rgb = _np(data["rgb"])[0, ..., :3].astype(np.uint8)
        depth = _np(data["depth"])[0, ..., 0].astype(np.float32) / 1000.0
        depth[depth <= 0] = np.nan
        T_cam_world = np.eye(4)
        T_cam_world[:3] = _np(params["extrinsic_cv"])[0]
        camera = PinholeCamera(
            intrinsics=_np(params["intrinsic_cv"])[0].astype(np.float64),
            extrinsics=np.linalg.inv(T_cam_world),
            near=0.01,
            far=10.0,
            height=rgb.shape[0],
            width=rgb.shape[1],
        )
        views[name] = CameraObservation(rgb=rgb, depth=depth, camera=camera, name=name)
    qpos = _np(obs["agent"]["qpos"])[0]
    return Observation(
        cameras=views,
        gripper_pose=tcp_pose(env),
        gripper_open=float(gripper_open),
        gripper_joint_positions=qpos[7:9].astype(np.float64),
        joint_positions=qpos[:7].astype(np.float64),
        joint_velocities=_np(obs["agent"]["qvel"])[0][:7].astype(np.float64),
    )
