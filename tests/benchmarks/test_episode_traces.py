"""``benchmarks/episode_traces.py``: how closed-loop episodes fail, from their per-decision traces."""

from __future__ import annotations

import gzip
import json
import math

import pytest

from benchmarks.episode_traces import (
    attach_traces,
    evaluation_of,
    expert_trace,
    first_departure,
    repeats_from,
    same_keypose,
    split_traces,
    task_summary,
    traces_path,
    turn_after_grasp,
    turn_deg,
)


def _decision(x=0.0, yaw_deg=0.0, open_=True, status="ok", **metrics):
    half = math.radians(yaw_deg) / 2
    return {
        "pose": [x, 0.0, 0.2, 0.0, 0.0, math.sin(half), math.cos(half)],
        "open": open_,
        "status": status,
        "task_metrics": metrics,
    }


def test_turns_and_repeated_keyposes_are_measured_with_their_thresholds():
    assert turn_deg(_decision(yaw_deg=10), _decision(yaw_deg=40)) == pytest.approx(30.0)
    assert same_keypose(_decision(x=0.0), _decision(x=0.009, yaw_deg=4.9))
    assert not same_keypose(_decision(x=0.0), _decision(x=0.011))  # 11 mm apart
    assert not same_keypose(_decision(), _decision(yaw_deg=5.1))
    assert not same_keypose(_decision(), _decision(open_=False))
    # the decision after the first closing one: how far it turns the grasped object
    grasp = [_decision(), _decision(open_=False, yaw_deg=5), _decision(open_=False, yaw_deg=20)]
    assert turn_after_grasp(grasp) == pytest.approx(15.0)
    assert turn_after_grasp(grasp[:2]) is None and turn_after_grasp([_decision()] * 3) is None
    # stuck: the last three decisions the same keypose; counted from the first of the repeats
    moving = [_decision(x=0.1 * i) for i in range(4)]
    assert repeats_from(moving) is None
    assert repeats_from([*moving, moving[-1], moving[-1]]) == 4
    assert repeats_from(moving[:2]) is None


def test_a_task_row_counts_the_failed_episodes_and_their_measures():
    solved = {
        "seed": 0,
        "success": True,
        "keyposes": [_decision(), _decision(open_=False), _decision(x=0.1, open_=False, yaw_deg=2)],
    }
    stuck = {
        "seed": 1,
        "success": False,
        "keyposes": [
            _decision(is_grasped=0.0, goal_dist=0.30),
            _decision(x=0.05, open_=False, yaw_deg=30, is_grasped=1.0, goal_dist=0.10),
            _decision(x=0.05, open_=False, yaw_deg=30, is_grasped=1.0, goal_dist=0.12),
            _decision(x=0.05, open_=False, yaw_deg=30, is_grasped=1.0, goal_dist=0.12),
        ],
    }
    unreachable = {
        "seed": 2,
        "success": False,
        "keyposes": [
            _decision(is_grasped=0.0, goal_dist=0.40),
            _decision(x=0.2, status="ik_failed", is_grasped=0.0, goal_dist=0.20),
        ],
    }
    row = task_summary("PickCube-v1", {"records": [solved, stuck, unreachable]})
    assert row["task"] == "PickCube" and row["episodes"] == 3 and row["failed"] == 2
    assert row["stuck"] == 1 and row["stuck from (median)"] == 2.0
    assert row["a move failed"] == 1 and row["decisions (median)"] == 3.0
    assert row["turn after grasp, deg (median, all episodes)"] == pytest.approx(1.0)  # 2 (solved), 0 (stuck)
    measures = row["task's measures, failed episodes (median)"]
    assert "is_grasped ever 1/2" in measures
    assert "goal_dist 0.16 (best 0.15)" in measures  # ends 0.12 and 0.20, best 0.10 and 0.20


def test_traces_leave_the_result_json_and_come_back_unchanged(tmp_path):
    result = tmp_path / "recipe_cpu-small.json"
    records = [{"seed": 7, "success": False, "keyposes": [_decision(), _decision(x=0.1)]}, {"seed": 8, "success": True}]
    entry = {"success": 0.0, "records": records}
    light = split_traces(result, "step_100", "PushCube-v1", entry)
    assert all("keyposes" not in r for r in light["records"]) and light["success"] == 0.0
    stored = json.loads(gzip.decompress(traces_path(result, "step_100", "PushCube-v1").read_bytes()))
    assert list(stored) == ["7"]
    report = {"evaluations": {"step_50": {}, "step_100": {"tasks": {"PushCube-v1": light}}, "step_100+x=1": {}}}
    key, evaluation = evaluation_of(report)
    assert key == "step_100"  # the latest plain step, not an acting override
    assert attach_traces(result, key, evaluation)["tasks"]["PushCube-v1"] == entry
    with pytest.raises(SystemExit, match="no evaluation 'step_9'"):
        evaluation_of(report, "step_9")


def test_a_sim_eval_report_splits_and_is_read_back_with_its_traces(tmp_path, monkeypatch, capsys):
    import sys

    from benchmarks import episode_traces

    records = [{"seed": 7, "success": False, "keyposes": [_decision(), _decision(), _decision()]}]
    report = {"seed": 7, "tasks": {"PushCube-v1": {"success": 0.0, "episodes": 1, "records": records}}}
    path = tmp_path / "shipped_eval.json"
    path.write_text(json.dumps(report))
    monkeypatch.setattr(sys, "argv", ["episode_traces.py", str(path), "--split"])
    episode_traces.main()
    light = json.loads(path.read_text())
    assert "keyposes" not in light["tasks"]["PushCube-v1"]["records"][0] and light["seed"] == 7
    assert traces_path(path, episode_traces.SIM_EVAL_KEY, "PushCube-v1").is_file()
    capsys.readouterr()
    monkeypatch.setattr(sys, "argv", ["episode_traces.py", str(path)])
    episode_traces.main()  # the split report reads as the whole one did: one stuck failure
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| PushCube |"))
    assert row.startswith("| PushCube | 1 | 1 | 3 | 1 |")  # 1 episode, failed, 3 decisions, stuck


def _expert_keyframes():
    return [_decision(x=0.0), _decision(x=0.1, open_=False), _decision(x=0.2, open_=False, yaw_deg=30)]


def test_the_first_departure_from_the_expert_and_what_tripped_it():
    expert = _expert_keyframes()
    same = first_departure(expert, expert)
    assert same["decision"] == "none" and same["causes"] == [] and same["ends"] == "as many decisions as keyframes"
    # 3 cm along x at decision 2
    shifted = first_departure([expert[0], _decision(x=0.13, open_=False), expert[2]], expert)
    assert shifted["decision"] == 2 and shifted["causes"] == ["position"]
    assert shifted["position_cm"] == pytest.approx(3.0) and shifted["rotation_deg"] == pytest.approx(0.0, abs=1e-6)
    # a 15 degree turn at decision 3 (30 -> 45 about z)
    turned = first_departure([*expert[:2], _decision(x=0.2, open_=False, yaw_deg=45)], expert)
    assert turned["decision"] == 3 and turned["causes"] == ["rotation"]
    assert turned["rotation_deg"] == pytest.approx(15.0) and turned["position_cm"] == pytest.approx(0.0)
    # the gripper still open where the expert closed it
    grip = first_departure([expert[0], _decision(x=0.1), expert[2]], expert)
    assert grip["decision"] == 2 and grip["causes"] == ["gripper"] and grip["position_cm"] == pytest.approx(0.0)
    # every criterion that trips is named
    both = first_departure([_decision(x=0.05, open_=False), *expert[1:]], expert)
    assert both["decision"] == 1 and both["causes"] == ["position", "gripper"]
    # just inside both thresholds (1.9 cm, 9.9 deg), and the same orientation written as -q
    near = [expert[0], _decision(x=0.119, open_=False), _decision(x=0.2, open_=False, yaw_deg=39.9)]
    flipped = {**expert[2], "pose": expert[2]["pose"][:3] + [-q for q in expert[2]["pose"][3:]]}
    assert first_departure(near, expert)["decision"] == "none"
    assert first_departure([*expert[:2], flipped], expert)["decision"] == "none"
    # no departure within the shorter one: the counts say which ran out
    short = first_departure(expert[:2], expert)
    assert short["decision"] == "none" and short["ends"] == "policy stopped short"
    assert short["policy_decisions"] == 2 and short["expert_keyframes"] == 3
    long = first_departure([*expert, expert[2]], expert)
    assert long["ends"] == "policy went on past the expert's keyframes" and long["policy_decisions"] == 4


def _write_demo(root, task, seed, keyframes):
    """A native episode whose keyframes are frames 1, 3 and 4 (frames 0 and 2 lie elsewhere)."""
    far = _decision(x=0.5, yaw_deg=90)
    frames = [far, keyframes[0], far, keyframes[1], keyframes[2]]
    episode = {
        "task": task,
        "seed": seed,
        "frames": {"gripper_pose": [f["pose"] for f in frames], "gripper_open": [float(f["open"]) for f in frames]},
        "keyframes": [1, 3, 4],
    }
    path = root / task / "episodes" / f"episode{seed}" / "episode.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(episode))
    return path


def test_failed_episodes_are_compared_with_the_expert_demo_of_their_seed(tmp_path, monkeypatch, capsys):
    import sys

    from benchmarks import episode_traces

    expert = _expert_keyframes()
    demos = tmp_path / "demos"
    for seed in (3, 4, 6, 7):
        path = _write_demo(demos, "PickCube-v1", seed, expert)
    assert expert_trace(path) == [{"pose": e["pose"], "open": e["open"]} for e in expert]
    records = [
        {"seed": 3, "success": False, "keyposes": [expert[0], _decision(x=0.13, open_=False), expert[2]]},
        {"seed": 4, "success": False, "keyposes": [*expert[:2], _decision(x=0.2, open_=False, yaw_deg=45)]},
        {"seed": 5, "success": False, "keyposes": [_decision(x=0.3)] * 3},  # no demo of seed 5
        {"seed": 6, "success": True, "keyposes": [_decision(x=0.3)] * 3},  # solved: not compared
        {"seed": 7, "success": False, "keyposes": expert[:2]},
    ]
    report = tmp_path / "eval.json"
    report.write_text(json.dumps({"tasks": {"PickCube-v1": {"success": 0.2, "records": records}}}))
    monkeypatch.setattr(sys, "argv", ["episode_traces.py", str(report)])
    episode_traces.main()
    plain = capsys.readouterr().out.splitlines()
    assert "compared with expert" not in plain[0]  # without --expert: the table as before
    out = tmp_path / "traces.json"
    monkeypatch.setattr(sys, "argv", ["episode_traces.py", str(report), "--expert", str(demos), "--json", str(out)])
    episode_traces.main()
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(plain[0][:-1]) and "departures" not in lines[0]
    assert lines[0].endswith(
        "| compared with expert | no expert demo | first departure (median) | departs on position"
        " | departs on rotation | departs on gripper | never departs |"
    )
    row = next(line for line in lines if line.startswith("| PickCube |"))
    assert row.startswith(plain[2][:-1])  # the old columns unchanged
    assert row.endswith("| 3 | 1 | 2.5 | 1 | 1 | 0 | 1 |")  # departs at 2 and 3, seed 5 without a demo
    task = json.loads(out.read_text())["tasks"][0]
    by_seed = {d["seed"]: d for d in task["departures"]}
    assert sorted(by_seed) == [3, 4, 7]
    assert by_seed[3]["decision"] == 2 and by_seed[3]["causes"] == ["position"]
    assert by_seed[3]["position_cm"] == pytest.approx(3.0)
    assert by_seed[4]["decision"] == 3 and by_seed[4]["rotation_deg"] == pytest.approx(15.0)
    assert by_seed[7] == {
        "seed": 7,
        "decision": "none",
        "causes": [],
        "position_cm": None,
        "rotation_deg": None,
        "ends": "policy stopped short",
        "expert_keyframes": 3,
        "policy_decisions": 2,
    }
    monkeypatch.setattr(sys, "argv", ["episode_traces.py", str(report), "--expert", str(tmp_path / "nowhere")])
    with pytest.raises(SystemExit, match="nowhere: no such directory"):
        episode_traces.main()
