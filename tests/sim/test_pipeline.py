"""End to end in simulation: expert demonstrations -> a few training steps -> closed-loop
evaluation of the trained policy, through the README's main command (``vihe quickstart``).

Needs the sim extra and a Vulkan device (or the software one scripts/setup.sh fetches)."""

from __future__ import annotations

import json

import pytest


@pytest.mark.needs_sim
def test_quickstart_generates_trains_and_evaluates_in_simulation(tmp_path, capsys):
    from vihe.cli import main

    out = tmp_path / "qs"
    code = main(
        [
            "quickstart",
            "--mode",
            "sim",
            "--tasks",
            "PickCube-v1",
            "--demos",
            "2",
            "--max-steps",
            "3",
            "--eval-episodes",
            "2",
            "--max-keyframe-steps",
            "4",
            "--shipped-episodes",
            "1",
            "--out",
            str(out),
            "--device",
            "cpu",
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "| PickCube-v1 |" in printed and "success table" in printed

    # the shipped policy first, on the first held-out seed, with its video
    shipped = json.loads((out / "shipped_eval.json").read_text())
    assert shipped["policy"] == "pretrained" and "shipped policy: PickCube-v1" in printed
    (record,) = shipped["tasks"]["PickCube-v1"]["records"]
    assert record["seed"] == 100_000 and "error" not in record and 1 <= record["keyframe_steps"] <= 4
    assert len(list((out / "shipped_videos" / "PickCube-v1").iterdir())) == 1

    demos = sorted((out / "demos" / "PickCube-v1" / "episodes").iterdir())
    assert len(demos) == 2 and all((d / "episode.json").is_file() for d in demos)
    (run,) = [p for p in out.iterdir() if p.name.startswith("run-")]
    report = json.loads((run / "sim_eval.json").read_text())
    task = report["tasks"]["PickCube-v1"]
    assert report["train_steps"] == 3 and task["episodes"] == 2
    assert task["success"] == sum(bool(r["success"]) for r in task["records"]) / 2
    assert [r["seed"] for r in task["records"]] == [100_000, 100_001]  # held-out seeds, never the demos'
    assert all(1 <= r["keyframe_steps"] <= 4 and "error" not in r for r in task["records"])
    assert (run / "stages.png").stat().st_size > 1000
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    videos = sorted((out / "videos" / "PickCube-v1").iterdir())
    assert len(videos) == 2 and all(v.stat().st_size > 1000 for v in videos)
