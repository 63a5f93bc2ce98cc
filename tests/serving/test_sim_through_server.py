"""The real-robot loop, end to end: the simulator stands in for the robot and acts through a
policy server (``vihe sim eval --policy ws://...``), deciding exactly what the policy decides
in-process."""

from __future__ import annotations

import json

import pytest


@pytest.mark.needs_sim
def test_sim_eval_through_the_server_matches_the_policy_in_process(tmp_path, capsys):
    from vihe.cli import main
    from vihe.policies.factory import make_policy
    from vihe.serving.server import PolicyServer, ServerThread
    from vihe.sim.evaluate import evaluate

    token = tmp_path / "token"
    token.write_text("tok-123\n")
    episodes = {"episodes": 2, "seed": 100_000, "max_keyframe_steps": 6, "progress": False}
    local = evaluate("pretrained", ["PickCube-v1"], **episodes, device="cpu")
    server = PolicyServer(make_policy("pretrained", device="cpu"), "pretrained", port=0, token="tok-123")
    with ServerThread(server) as s:
        argv = ["sim", "eval", "--policy", s.url, "--token-file", str(token), "--tasks", "PickCube-v1"]
        argv += ["--episodes", "2", "--seed", "100000", "--max-keyframe-steps", "6", "--json", str(tmp_path / "r.json")]
        assert main(argv) == 0
        served = json.loads((tmp_path / "r.json").read_text())
        assert main([*argv[:4], "--tasks", "PickCube-v1", "--episodes", "1"]) == 2  # no token: refused
        assert "HTTP 401" in capsys.readouterr().err
    for mine, theirs in zip(local["tasks"]["PickCube-v1"]["records"], served["tasks"]["PickCube-v1"]["records"]):
        assert (mine["success"], mine["keyframe_steps"]) == (theirs["success"], theirs["keyframe_steps"])
        assert "error" not in theirs
    assert served["policy"] == s.url
