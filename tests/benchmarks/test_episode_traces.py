"""``benchmarks/episode_traces.py``: how closed-loop episodes fail, from their per-decision traces."""

from __future__ import annotations

import gzip
import json
import math

import pytest

from benchmarks.episode_traces import (
    attach_traces,
    evaluation_of,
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
