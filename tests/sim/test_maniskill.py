"""ManiSkill observations as vihe Observations: cameras, depth and poses agree with the simulator.

Needs the ``sim`` extra (and a Vulkan device or ``scripts/fetch_vulkan.sh``); skipped without it.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from vihe.errors import ConfigError


@pytest.fixture(scope="module")
def pick_cube():
    from vihe.sim.maniskill import make_env

    env = make_env("PickCube-v1", image_size=64)
    obs, _ = env.reset(seed=0)
    yield env, obs
    env.close()


@pytest.mark.needs_sim
def test_camera_geometry_back_projects_onto_the_cube(pick_cube):
    from vihe.data.pointcloud import fuse_point_cloud
    from vihe.sim.maniskill import CAMERAS, WORKSPACE, to_observation

    env, obs = pick_cube
    o = to_observation(obs, env, gripper_open=1.0)
    assert set(o.cameras) == set(CAMERAS)
    cube = env.unwrapped.cube.pose.p[0].cpu().numpy()
    half = 0.02
    hits = 0
    for name in ("front", "left_shoulder", "right_shoulder", "wrist"):
        view = o.cameras[name]
        uv, _ = view.camera.project(cube[None])
        u, v = np.round(uv[0]).astype(int)
        assert 0 <= u < 64 and 0 <= v < 64, name
        point = view.camera.depth_to_world(view.depth)[v, u]
        # The pixel of the cube's centre sees the cube's surface: within its half diagonal.
        assert np.linalg.norm(point - cube) <= half * np.sqrt(3) + 0.01, name
        hits += 1
    assert hits == 4
    points, _ = fuse_point_cloud(o, CAMERAS, WORKSPACE)
    assert len(points) > 1000 and (np.abs(points[:, 2]) < 0.01).mean() > 0.2  # much of it is the table top
    # Gripper pose: xyzw, unit, where the TCP is.
    tcp = env.unwrapped.agent.tcp.pose.p[0].cpu().numpy()
    np.testing.assert_allclose(o.gripper_pose[:3], tcp, atol=1e-6)
    assert np.isclose(np.linalg.norm(o.gripper_pose[3:]), 1.0) and o.gripper_pose[6] >= 0


@pytest.mark.needs_sim
@pytest.mark.parametrize("task, channel", [("PickCube-v1", 1), ("PushCube-v1", 0), ("PullCube-v1", 0)])
def test_the_goal_is_in_the_point_cloud_at_the_goal(task, channel):
    """Every task's goal marker shows in RGB and depth, so the fused cloud has points of its colour
    at the goal: PickCube's green sphere (which ManiSkill alone hides from the sensor cameras, so
    none were there) and PushCube's red-and-white target."""
    from vihe.data.pointcloud import fuse_point_cloud
    from vihe.sim.maniskill import CAMERAS, WORKSPACE, make_env, task_spec, to_observation

    env = make_env(task, image_size=64)
    try:
        for seed in (0, 1):
            obs, _ = env.reset(seed=seed)
            points, colors = fuse_point_cloud(to_observation(obs, env, 1.0), CAMERAS, WORKSPACE)
            goal = getattr(env.unwrapped, task_spec(task).goal).pose.p[0].cpu().numpy()
            others = [c for c in range(3) if c != channel]
            green = (colors[:, channel] > 0.5) & (colors[:, others[0]] < 0.35) & (colors[:, others[1]] < 0.35)
            near = np.linalg.norm(points - goal, axis=1) < 0.05
            assert (green & near).sum() >= 10, (seed, int(green.sum()))
            # and those green points sit at the goal (centre within 1.5 cm in the plane)
            np.testing.assert_allclose(points[green & near, :2].mean(0), goal[:2], atol=0.015)
    finally:
        env.close()


def test_unknown_task_is_named():
    from vihe.sim.maniskill import task_spec

    with pytest.raises(ConfigError, match="unknown task 'PickCub-v1'"):
        task_spec("PickCub-v1")


@pytest.mark.needs_sim
def test_expert_recording_finds_keyframes_and_renders_restored_states(pick_cube):
    from vihe.sim.demos import record_expert, render_frame

    env, _ = pick_cube
    trajectory = record_expert(env, "PickCube-v1", seed=1)
    assert trajectory.success
    n = trajectory.num_frames
    assert (
        trajectory.tcp_poses.shape == (n, 7)
        and trajectory.joint_velocities.shape == (n, 7)
        and len(trajectory.states) == n
    )
    keyframes = trajectory.keyframes()
    assert keyframes[-1] == n - 1
    # The gripper closes once: open before the grasp, closed from then on.
    changes = np.flatnonzero(np.diff(trajectory.gripper_open))
    assert len(changes) == 1 and trajectory.gripper_open[0] == 1 and trajectory.gripper_open[-1] == 0
    assert any(abs(k - (changes[0] + 1)) <= 1 for k in keyframes)  # a keyframe where the gripper closes
    # Rendering a past frame restores its state: the TCP is where it was recorded.
    frame = keyframes[len(keyframes) // 2]
    obs = render_frame(env, trajectory, frame)
    np.testing.assert_allclose(obs.gripper_pose[:3], trajectory.tcp_poses[frame, :3], atol=1e-6)
    assert obs.gripper_open == trajectory.gripper_open[frame]


@pytest.mark.needs_sim
def test_generate_writes_resumable_episodes_the_trainer_reads(tmp_path):
    import json

    from vihe.data.episodes import find_episodes
    from vihe.data.samples import cache_episodes
    from vihe.sim.generate import GenerateOptions, generate
    from vihe.sim.maniskill import CAMERAS, SCENE_SETTINGS, WORKSPACE

    options = GenerateOptions(image_size=32, frame_stride=20)
    summary = generate(["PickCube-v1"], 1, tmp_path, seed=3, options=options, progress=False)
    assert summary["PickCube-v1"]["episodes"] == 1
    (episode,) = find_episodes(tmp_path / "PickCube-v1")
    assert episode.path.name == "episode3" and episode.meta["seed"] == 3
    assert episode.settings == SCENE_SETTINGS  # training needs no --set for the scene
    keyframes = episode.keyframes
    assert keyframes[-1] == episode.num_frames - 1 and len(keyframes) >= 2
    ignore = np.array([s.ignore_collisions for s in episode.states])
    assert set(np.unique(ignore)) <= {0.0, 1.0}
    stamp = episode.marker_file.stat().st_mtime_ns
    again = generate(["PickCube-v1"], 1, tmp_path, seed=3, options=options, progress=False)  # resumes: nothing to do
    assert again["PickCube-v1"]["seeds_tried"] == 1 and episode.marker_file.stat().st_mtime_ns == stamp
    assert json.loads((tmp_path / "PickCube-v1" / "attempts.json").read_text())["3"]["success"]
    (cached,) = cache_episodes(
        [episode.path], cameras=CAMERAS, bounds=WORKSPACE, frame_stride=20, cache_dir=tmp_path / "c", progress=False
    )
    assert len(cached) >= 2 and all(len(cached.cloud(i)[0]) > 100 for i in range(len(cached)))


@pytest.mark.needs_sim
def test_generate_with_perturbations_records_them_and_the_depth_noise_is_in_the_episode(tmp_path):
    import json

    from vihe.data.episodes import find_episodes
    from vihe.sim.generate import GenerateOptions, generate
    from vihe.sim.maniskill import FIXED_CAMERAS
    from vihe.sim.perturb import draw_episode, parse_perturbations

    options = GenerateOptions(image_size=32, frame_stride=40)
    perturb = "depth_noise:heavy,table_color,distractors"
    generate(["PickCube-v1"], 1, tmp_path / "plain", seed=3, options=options, progress=False)
    generate(["PickCube-v1"], 1, tmp_path / "perturbed", seed=3, options=options, progress=False, perturb=perturb)
    (plain,), (perturbed,) = (find_episodes(tmp_path / n / "PickCube-v1") for n in ("plain", "perturbed"))
    recorded = perturbed.meta["perturbation"]
    expected = draw_episode(parse_perturbations(perturb), 3, tuple(FIXED_CAMERAS)).record()
    assert [d.pop("position") is not None for d in recorded["distractors"]] == [True] * len(expected["distractors"])
    for d in expected["distractors"]:
        d.pop("position")
    assert recorded == expected  # the seed's values, as drawn
    attempts = json.loads((tmp_path / "perturbed" / "PickCube-v1" / "attempts.json").read_text())
    assert attempts["3"]["perturbation"]["table_color"] == expected["table_color"]
    assert "perturbation" not in plain.meta
    # the same seed's frame 0: the arm and scene are the plain one's, the table's colour and the
    # depth are not (80 % of the valid pixels noisy)
    a, b = (e.observation(0, cameras=("front",)).cameras["front"] for e in (plain, perturbed))
    assert np.abs(a.rgb.astype(int) - b.rgb).mean() > 5
    valid = np.isfinite(a.depth) & np.isfinite(b.depth)
    changed = np.abs(a.depth - b.depth)[valid] > 1e-4
    assert 0.6 < changed.mean() < 0.9
    np.testing.assert_allclose(plain.states[0].gripper_pose, perturbed.states[0].gripper_pose, atol=1e-6)
    with pytest.raises(Exception, match="object_size: applies to"):
        generate(["StackCube-v1"], 1, tmp_path / "x", options=options, progress=False, perturb="object_size")
    for other in (None, "table_color"):  # more demonstrations into the same folder: the same factors only
        with pytest.raises(Exception, match=r"holds demonstrations made with perturbations \['depth_noise', 'dis"):
            generate(["PickCube-v1"], 2, tmp_path / "perturbed", seed=3, options=options, progress=False, perturb=other)


def test_collision_labels_follow_the_contact_moves_rule():
    from vihe.sim.demos import Trajectory, collision_labels

    n = 10
    opened = np.array([1, 1, 1, 1, 0, 0, 0, 0, 0, 0], dtype=float)  # closes at frame 4, keyframes 3, 4, 9
    t = Trajectory("t", 0, True, 0.0, np.zeros((n, 7)), np.zeros((n, 7)), np.zeros((n, 2)), np.zeros((n, 7)), opened)
    labels = collision_labels(t, [2, 3, 4, 9])
    # 0..2: a free move with the gripper open -> avoid collisions; 3: the approach that ends in the
    # close; 4: the close; 5..9: carrying -> ignore collisions.
    assert labels.tolist() == [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]


def test_keyposes_take_the_command_where_contact_blocks_or_shut_fingers_press():
    from vihe.sim.demos import Trajectory

    # Keyframes 1..6: measured TCP at the origin, the command 2 mm below it (1, 3, 4), 2 mm aside
    # (2), 15 mm aside (5), 2 mm below with the gripper open (6).
    n = 7
    measured = np.tile([0.0, 0, 0.05, 0, 0, 0, 1], (n, 1))
    command = measured.copy()
    command[[1, 3, 4, 6], 2] -= 0.002
    command[2, 0] += 0.002
    command[5, 0] += 0.015
    fingers = np.zeros((n, 2))
    fingers[3] = 0.02  # closed on a cube: it holds it, and a held load's lag is no press
    opened = np.array([1, 0, 0, 0, 0, 0, 1], dtype=float)
    zeros = np.zeros((n, 7))
    t = Trajectory("t", 0, True, 0.0, zeros, zeros, fingers, measured, opened, command_tcp_poses=command)
    poses = t.keyposes(list(range(1, n)))
    assert [bool(np.allclose(poses[k], command[k])) for k in range(1, n)] == [True, False, False, True, True, False]
    assert np.allclose(poses[[0, 2, 3, 6]], measured[[0, 2, 3, 6]])


def test_held_object_target_puts_the_object_where_the_expert_had_it():
    from scipy.spatial.transform import Rotation

    from vihe.sim.evaluate import held_object_target

    rng = np.random.default_rng(0)

    def matrix(pose):
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = Rotation.from_quat(pose[3:]).as_matrix(), pose[:3]
        return m

    def pose(m):
        return np.concatenate([m[:3, 3], Rotation.from_matrix(m[:3, :3]).as_quat()])

    def random_pose(deg):
        return matrix(
            np.concatenate(
                [rng.uniform(-0.3, 0.3, 3), Rotation.from_rotvec(rng.normal(size=3) * np.radians(deg)).as_quat()]
            )
        )

    expert_tcp, in_hand, tcp = random_pose(90), random_pose(20), random_pose(90)
    expert_object = expert_tcp @ in_hand
    # The same grasp as the expert's: the object keyframe is the expert's TCP keyframe.
    same = held_object_target(pose(expert_object), pose(tcp), pose(tcp @ in_hand))
    assert np.allclose(matrix(same), expert_tcp, atol=1e-9) and same[6] >= 0
    # A grasp that settled 1.5 degrees and 2 mm differently: the hand moves so the object lands.
    slipped = in_hand @ matrix(np.concatenate([[0.002, 0, 0], Rotation.from_euler("y", 1.5, degrees=True).as_quat()]))
    target = held_object_target(pose(expert_object), pose(tcp), pose(tcp @ slipped))
    assert np.allclose(matrix(target) @ slipped, expert_object, atol=1e-9)


@pytest.mark.needs_sim
def test_executor_reaches_keyposes_within_a_millimetre_and_the_oracle_succeeds(pick_cube):
    from vihe.sim.evaluate import evaluate
    from vihe.sim.executor import KeyposeExecutor

    env, _ = pick_cube
    env.reset(seed=0)
    executor = KeyposeExecutor(env)
    start = executor.tcp()
    for collision_avoidance in (False, True):
        target = start.copy()
        target[:3] += np.array([0.05, -0.04, -0.03]) * (1 if collision_avoidance else -1)
        move = executor.execute(target, gripper_open=True, collision_avoidance=collision_avoidance)
        assert move.status == "ok" and move.position_error_mm < 1.0 and move.rotation_error_deg < 1.0
    closed = executor.execute(executor.tcp(), gripper_open=False, collision_avoidance=False)
    assert closed.status == "ok" and executor.qpos()[7:9].sum() < 0.02  # fingers closed on nothing
    report = evaluate("oracle", ["PickCube-v1"], 2, seed=0, image_size=32, progress=False)
    task = report["tasks"]["PickCube-v1"]
    assert task["episodes"] == 2 and task["success"] == 1.0 and report["mean"] == 1.0
    assert report["oracle_frame"] == "object" and "policy_sha256" not in report  # no weights to name
    # The carry to the goal is replayed as the cube's pose: at least one keyframe per episode.
    assert all(r["object_keyframes"] >= 1 for r in task["records"])


@pytest.mark.needs_sim
def test_executor_kinematics_time_profile_and_load_offset(pick_cube):
    from vihe.sim.executor import KeyposeExecutor

    env, _ = pick_cube
    env.reset(seed=1)
    executor = KeyposeExecutor(env, speed=0.5)
    assert np.abs(executor.forward_kinematics(executor.qpos()[:7]) - executor.tcp()).max() < 1e-4
    # A plan to where the command already is comes back empty: no move, not a crash (an episode
    # of a held cube's sag once raised IndexError here).
    assert executor.move_rrt(executor.tcp()) == ("ok", 0)
    # A time-parameterised path starts and ends at rest: its first and last steps are the smallest.
    path = np.linspace(executor.qpos()[:7], executor.qpos()[:7] + 0.3, 20)
    timed = executor.time_parameterise(path)
    steps = np.abs(np.diff(np.vstack([path[:1], timed]), axis=0)).max(axis=1)
    assert np.allclose(timed[-1], path[-1], atol=1e-6) and steps.max() <= 0.5 * env.unwrapped.control_timestep * 1.05
    assert steps[0] < 0.5 * steps.max() and steps[-1] < 0.5 * steps.max()
    # The load's offset is added to every aim; corrections learn it back; opening clears it. The
    # gripper holds the cube (shut on nothing, paths start from the arm: the next test).
    from vihe.sim.maniskill import object_pose

    cube = object_pose(env, "cube")[:3]
    above = executor.tcp()
    above[:3] = cube + [0, 0, 0.05]
    assert executor.execute(above, gripper_open=True, collision_avoidance=False).status == "ok"
    at_cube = above.copy()
    at_cube[:3] = cube
    assert executor.execute(at_cube, gripper_open=False, collision_avoidance=False).status == "ok"
    assert executor.qpos()[7:9].sum() > 0.02 and not executor.fingers_shut()  # the cube is between them
    executor.corrections, executor.offset = 0, np.array([0.0, 0.0, 0.003])
    target = executor.tcp() + np.array([0.03, 0.0, 0.0, 0, 0, 0, 0])
    assert executor.execute(target, gripper_open=False, collision_avoidance=False).status == "ok"
    np.testing.assert_allclose(executor.start_configuration()[:7], executor.command)  # paths start at the command
    assert 0.002 < executor.tcp()[2] - target[2] < 0.004  # aimed 3 mm above the target
    executor.corrections = 3
    move = executor.execute(target + np.array([0, 0.02, 0, 0, 0, 0, 0]), gripper_open=False, collision_avoidance=False)
    assert move.status == "ok" and move.position_error_mm < 1.0 and abs(executor.offset[2]) < 0.0015
    executor.set_gripper(True)
    assert not executor.offset.any()


@pytest.mark.needs_sim
def test_shut_fingers_leave_a_pressed_cube_where_it_is(pick_cube):
    """Closed on nothing, the fingers press 3 mm into the cube's top (a push from above, as
    StackPyramid's expert drags cube A), then the arm leaves almost sideways: a path from that
    pressing command would drag the cube along (17 mm here); from the arm's measured joints, as
    the expert plans, it stays within a millimetre."""
    from vihe.sim.executor import KeyposeExecutor
    from vihe.sim.maniskill import object_pose

    env, _ = pick_cube
    env.reset(seed=1)
    executor = KeyposeExecutor(env, corrections=0)
    executor.set_gripper(False)
    assert executor.fingers_shut()
    cube = object_pose(env, "cube")[:3]
    target = executor.tcp()
    target[:3] = cube + [0, 0, 0.06]
    assert executor.execute(target, gripper_open=False, collision_avoidance=False).status == "ok"
    target[2] = cube[2] + 0.027  # the shut fingertips meet the top with the TCP at ~ +0.030
    assert executor.execute(target, gripper_open=False, collision_avoidance=False).status == "ok"
    pressed = object_pose(env, "cube")[:3]
    assert executor.tcp()[2] - target[2] > 0.002  # held up by the cube: pressing
    np.testing.assert_allclose(executor.start_configuration(), executor.qpos())  # from the arm
    away = target.copy()
    away[:3] += [0.0, 0.15, 0.015]
    assert executor.execute(away, gripper_open=False, collision_avoidance=False).status == "ok"
    assert np.linalg.norm(object_pose(env, "cube")[:3] - pressed) < 1e-3


@pytest.mark.needs_sim
def test_lowpoly_robot_keeps_the_physics_and_swaps_visuals(tmp_path, monkeypatch):
    import xml.etree.ElementTree as ET

    from mani_skill.agents.robots.panda.panda_wristcam import PandaWristCam

    from vihe.sim.assets import lowpoly_panda_urdf

    monkeypatch.setenv("VIHE_CACHE_DIR", str(tmp_path))
    source = PandaWristCam.urdf_path
    low = lowpoly_panda_urdf(source)
    assert lowpoly_panda_urdf(source) == low  # the same folder each time (and in every process)
    assert low.is_file() and low.with_suffix(".srdf").is_file()
    tree = ET.parse(low).getroot()
    meshes = [m.get("filename") for m in tree.iter("mesh")]
    assert meshes and all((low.parent / m).is_file() for m in meshes)
    assert not any(m.endswith(".glb") or "d415" in m for m in meshes)
    assert len(list(tree.iter("joint"))) == len(list(ET.parse(Path(source)).getroot().iter("joint")))

    # only the env that asks for it draws the low-poly arm: ManiSkill's agent class is untouched
    from vihe.sim.maniskill import make_env

    env = make_env("PickCube-v1", image_size=16)
    try:
        agent = env.unwrapped.agent
        assert Path(agent.urdf_path).name.endswith("_lowpoly.urdf") and agent.planning_urdf_path == source
        assert agent.uid == "panda_wristcam" and env.unwrapped.robot_uids == "panda_wristcam"
    finally:
        env.close()
    assert PandaWristCam.urdf_path == source and not hasattr(PandaWristCam, "planning_urdf_path")


@pytest.mark.needs_sim
def test_eval_writes_a_video_per_episode(tmp_path):
    from vihe.sim.evaluate import evaluate

    report = evaluate("oracle", ["PushCube-v1"], 1, seed=0, image_size=32, progress=False, video_dir=str(tmp_path))
    (record,) = report["tasks"]["PushCube-v1"]["records"]
    assert "error" not in record and record["success"]  # a video of an episode that ran, not of a crash
    assert record["video"] and Path(record["video"]).stat().st_size > 1000


def test_sim_commands_fail_clearly(tmp_path, capsys):
    from vihe.cli import main

    assert main(["sim", "generate", "--tasks", "PickCub-v1", "--episodes", "1", "--out", str(tmp_path)]) == 2
    assert "unknown task 'PickCub-v1'" in capsys.readouterr().err
    assert main(["sim", "eval", "--policy", "oracle", "--tasks", "Nope-v1", "--episodes", "1"]) == 2
    assert "unknown task 'Nope-v1'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["sim", "eval", "--policy", "oracle", "--tasks", "PickCube-v1", "--oracle-frame", "hand"])
    assert "invalid choice: 'hand'" in capsys.readouterr().err
    if importlib.util.find_spec("mani_skill") is None:
        assert main(["sim", "generate", "--tasks", "PickCube-v1", "--episodes", "1", "--out", str(tmp_path)]) == 2
        assert "pip install 'vihe[sim]'" in capsys.readouterr().err


@pytest.mark.needs_sim
def test_a_policy_error_stops_the_run_and_a_simulator_error_fails_its_episode(monkeypatch):
    """A plain policy's RuntimeError (a torch error's type) is a bug: it stops the run, though
    ManiSkill's rollout exceptions are RuntimeErrors too. The simulator's RuntimeError is a
    failed episode: an oracle episode that raises after its expert succeeded counts as a
    failure (not left out of the rate), and the next episode runs."""
    from vihe.sim import evaluate as ev

    class Raising:
        def reset(self):
            pass

        def select_action(self, observation, instruction):
            raise RuntimeError("broken policy")

    with pytest.raises(RuntimeError, match="broken policy"):
        ev.evaluate(Raising(), ["PushCube-v1"], 2, seed=0, image_size=32, progress=False)

    from vihe.sim import executor as ex

    calls = {"seed": None}
    original = ex.KeyposeExecutor.execute

    def flaky(self, *args, **kwargs):  # the second episode's replay crashes after its expert ran
        if calls["seed"] == 1:
            raise RuntimeError("executor crashed")
        return original(self, *args, **kwargs)

    from vihe.sim.oracle import OraclePolicy

    original_begin = OraclePolicy.begin_episode

    def begin(self, context):
        calls["seed"] = context.seed
        return original_begin(self, context)

    monkeypatch.setattr(ex.KeyposeExecutor, "execute", flaky)
    monkeypatch.setattr(OraclePolicy, "begin_episode", begin)
    report = ev.evaluate("oracle", ["PushCube-v1"], 3, seed=0, image_size=32, progress=False)
    task = report["tasks"]["PushCube-v1"]
    first, second, third = task["records"]
    assert first["expert_success"] and first["success"] and second["expert_success"] and not second["success"]
    assert third["success"]  # the run went on after the failed episode
    assert second["error"] == "RuntimeError: executor crashed"
    assert (task["success"], task["episodes"], task["errors"]) == (2 / 3, 3, 1)


@pytest.mark.needs_sim
def test_eval_in_two_worker_processes_gives_the_serial_records():
    """Each worker builds its own env and oracle: the records are the serial ones, in seed order
    (timings aside), whichever worker ran which seed."""
    from vihe.sim.evaluate import evaluate

    def without_timing(report):
        return [
            {k: v for k, v in r.items() if k not in ("seconds", "planning_ms")}
            for r in report["tasks"]["PickCube-v1"]["records"]
        ]

    serial = evaluate("oracle", ["PickCube-v1"], 2, seed=0, image_size=32, progress=False)
    parallel = evaluate("oracle", ["PickCube-v1"], 2, seed=0, image_size=32, progress=False, workers=2)
    assert [r["seed"] for r in parallel["tasks"]["PickCube-v1"]["records"]] == [0, 1]
    assert without_timing(parallel) == without_timing(serial) and len(without_timing(serial)[0]["keyposes"]) >= 2
    assert parallel["policy"] == serial["policy"] == "oracle" and parallel["mean"] == serial["mean"]


def test_failure_causes_name_why_each_episode_failed():
    from vihe.sim.evaluate import failure_cause, failure_causes

    records = [
        {"seed": 0, "expert_success": False},  # not counted: the expert did not solve it
        {"seed": 1, "expert_success": True, "success": True, "failed_moves": []},
        {"seed": 2, "expert_success": True, "success": False, "failed_moves": ["ik_failed", "plan_failed"]},
        {"seed": 3, "expert_success": True, "success": False, "failed_moves": []},
        {"seed": 4, "success": False, "error": "RuntimeError: boom"},
        {"seed": 5, "success": False, "timed_out": True, "failures": 0},
    ]
    assert [failure_cause(r) for r in records] == [None, None, "ik_failed", "not_achieved", "error", "timeout"]
    assert failure_causes(records) == {"error": 1, "ik_failed": 1, "not_achieved": 1, "timeout": 1}


@pytest.mark.needs_sim
def test_policy_counts_replaying_the_expert_scores_one_and_standing_still_times_out():
    """The policy path counts what it should: a policy that sends the expert's own keyposes of
    each seed succeeds on every seed, one that never moves times out on every seed."""
    from vihe.policies.base import Action
    from vihe.sim import evaluate as ev
    from vihe.sim.demos import demonstration_keyframes, record_expert
    from vihe.sim.maniskill import make_env

    task, seeds = "PushCube-v1", (0, 1)
    env = make_env(task, image_size=32)
    plans = []
    for s in seeds:
        trajectory = record_expert(env, task, s)
        assert trajectory.success
        keyframes, labels = demonstration_keyframes(trajectory)
        plans.append(
            [
                Action(
                    trajectory.tcp_poses[k], bool(trajectory.gripper_open[k] > 0.5), bool(labels[max(k - 1, 0)] < 0.5)
                )
                for k in keyframes
            ]
        )
    env.close()

    class Replay:  # the expert's keyposes of the episode's seed, one per call
        def __init__(self):
            self.episode, self.step = -1, 0

        def reset(self):
            self.episode, self.step = self.episode + 1, 0

        def select_action(self, observation, instruction):
            plan = plans[self.episode]
            self.step += 1
            return plan[min(self.step - 1, len(plan) - 1)]

    class StandStill:
        def reset(self):
            pass

        def select_action(self, observation, instruction):
            return Action(observation.gripper_pose, True, True)

    report = ev.evaluate(Replay(), [task], len(seeds), seed=seeds[0], image_size=32, progress=False)
    t = report["tasks"][task]
    assert (t["success"], t["episodes"], t["timeouts"], t["errors"]) == (1.0, 2, 0, 0)
    assert all(r["keyframe_steps"] <= len(p) for r, p in zip(t["records"], plans))
    assert all(r["task_metrics"]["success"] == 1.0 for r in t["records"])  # the task's own final evaluation
    for r, plan in zip(t["records"], plans):  # every decision in the trace: what was asked, how it went
        trace = r["keyposes"]
        assert len(trace) == r["keyframe_steps"]
        asked = [(np.round(a.pose, 4).tolist(), a.gripper_open) for a in plan[: len(trace)]]
        assert all(np.allclose(k["pose"], p, atol=1e-4) and k["open"] == o for k, (p, o) in zip(trace, asked))
        assert [k["task_metrics"]["success"] for k in trace] == [0.0] * (len(trace) - 1) + [1.0]
    report = ev.evaluate(StandStill(), [task], 2, seed=0, image_size=32, progress=False, max_keyframe_steps=2)
    t = report["tasks"][task]
    assert (t["success"], t["episodes"], t["timeouts"], t["errors"]) == (0.0, 2, 2, 0)
    assert t["failure_causes"] == {"timeout": 2}
    assert all(r["task_metrics"]["success"] == 0.0 for r in t["records"])
    assert all(len(r["keyposes"]) == 2 and all(k["status"] == "ok" for k in r["keyposes"]) for r in t["records"])


@pytest.mark.needs_sim
def test_lift_peg_upright_keyframes_include_the_planned_stops_and_the_oracle_succeeds():
    """LiftPegUpright's expert lifts, swings the peg upright and lowers it without the arm coming to
    rest in between: those keyframes are the ends of its planned moves (command stops). Its loose
    grasp (closing command -0.6) lets the peg swing in the fingers; the executor grips the same."""
    from vihe.data.keyframes import discover_keyframes
    from vihe.sim.demos import MANISKILL_STOPPING_DELTA, demonstration_keyframes, record_expert
    from vihe.sim.evaluate import evaluate
    from vihe.sim.maniskill import make_env

    env = make_env("LiftPegUpright-v1", image_size=32)
    trajectory = record_expert(env, "LiftPegUpright-v1", 2)
    env.close()
    keyframes, _ = demonstration_keyframes(trajectory)
    measured_only = discover_keyframes(trajectory.gripper_open, trajectory.joint_velocities, MANISKILL_STOPPING_DELTA)

    def lift(frames):  # how high the closed gripper's keyframes carry the peg
        heights = trajectory.tcp_poses[[k for k in frames if trajectory.gripper_open[k] < 0.5], 2]
        return heights.max() - heights.min()

    assert lift(keyframes) > 0.15 and lift(measured_only) < 0.01  # the arm's rests alone miss the lift
    report = evaluate("oracle", ["LiftPegUpright-v1"], 1, seed=2, image_size=32, progress=False)
    assert report["tasks"]["LiftPegUpright-v1"]["success"] == 1.0


@pytest.mark.needs_sim
def test_known_harmless_simulator_messages_are_dropped_and_others_still_show():
    import logging
    import warnings

    from vihe.sim.maniskill import _import_maniskill

    _import_maniskill()
    from mani_skill.utils.logging_utils import logger

    logged = []
    handler = logging.Handler()
    handler.emit = lambda record: logged.append(record.getMessage())
    logger.addHandler(handler)
    try:
        logger.warning("panda_wristcam is not in the task's list of supported robots. Code may not run as intended")
        logger.warning('Requested to use render device "sapien_cuda", but CUDA device was not found. Falling back')
        logger.warning("panda is not in the task's list of supported robots. Code may not run as intended")
        logger.warning("No initial pose set for actor builder of goal_region, setting to default pose q=[1,0,0,0]")
        logger.warning("No initial pose set for actor builder of cube, setting to default pose q=[1,0,0,0]")
    finally:
        logger.removeHandler(handler)
    assert logged == [
        "panda is not in the task's list of supported robots. Code may not run as intended",
        "No initial pose set for actor builder of cube, setting to default pose q=[1,0,0,0]",
    ]
    with warnings.catch_warnings(record=True) as caught:
        for module in ("sapien._vulkan_tricks", "sapien.render"):
            message = "Failed to find system libvulkan. Fallback to SAPIEN builtin libvulkan."
            warnings.warn_explicit(message, UserWarning, "x.py", 1, module=module, registry={})
    assert len(caught) == 1  # dropped from SAPIEN's loader check only: from elsewhere it still shows
