"""``benchmarks.common``: every result written says where, when and from which commit it came, and
a result is found by its name wherever it lives."""

from __future__ import annotations

import json
import subprocess

import pytest

from benchmarks.common import REPO, result_path, result_paths, run_missing_evaluations, write_json


def test_a_written_result_records_its_commit_machine_and_date_first(tmp_path):
    write_json(tmp_path / "r.json", {"recorded": {"commit": "stale"}, "rows": [1, 2]})
    data = json.loads((tmp_path / "r.json").read_text())
    git = ["git", "rev-parse", "--short", "HEAD"]
    head = subprocess.run(git, cwd=REPO, capture_output=True, text=True, check=True).stdout
    assert list(data) == ["recorded", "rows"] and data["rows"] == [1, 2]
    assert data["recorded"]["commit"].removesuffix("+dirty") == head.strip()  # the stale one replaced
    assert data["recorded"]["date"][:4].isdigit() and "cores" in data["recorded"]["machine"]


def test_a_result_names_the_commit_its_process_started_from_and_says_if_the_checkout_moved(tmp_path, monkeypatch):
    from benchmarks import common

    write_json(tmp_path / "same.json", {})
    same = json.loads((tmp_path / "same.json").read_text())["recorded"]
    assert same["commit"] == common._START["commit"] and "commit_at_write" not in same
    assert same["started"] <= same["date"]
    monkeypatch.setattr(common, "_commit", lambda: "abc1234")  # committed while the run went on
    write_json(tmp_path / "moved.json", {})
    moved = json.loads((tmp_path / "moved.json").read_text())["recorded"]
    assert moved["commit"] == common._START["commit"] and moved["commit_at_write"] == "abc1234"


def test_a_studys_child_run_names_the_commit_it_started_from_not_the_studys(tmp_path, monkeypatch):
    import sys

    from benchmarks import common

    monkeypatch.setattr(common, "_commit", lambda: "child12")  # the checkout moved after the study began
    out = tmp_path / "child.json"
    common.run_missing_evaluations([([sys.executable, "-c", f"open({str(out)!r}, 'w').write('{{}}')"], out)])
    assert json.loads(out.read_text())["recorded"]["commit"] == "child12"


def test_results_are_found_by_name_in_benchmarks_and_in_the_studies():
    assert result_path("sim.json") == REPO / "benchmarks" / "results" / "sim.json"
    assert result_path("oracle_precision.json") == (
        REPO / "experiments" / "insertion_precision" / "results" / "oracle_precision.json"
    )
    recipes = [p.name for p in result_paths("recipe_*.json")]
    assert recipes == sorted(recipes) and "recipe_cpu-small_d40_10000.json" in recipes  # benchmarks/results
    assert "recipe_cpu-small_d40.json" in recipes  # experiments/recipe_variants/results


def _eval_command(policy: str, out, *sets: str) -> list[str]:
    """A ``vihe sim eval`` command line as the studies build it; "false" runs in its place, so a
    run that is not skipped fails the test."""
    return [
        "false",
        "sim",
        "eval",
        "--policy",
        policy,
        "--seed",
        "7",
        *[x for s in sets for x in ("--set", s)],
        "--json",
        str(out),
    ]


def test_a_study_skips_the_evaluations_already_written_by_the_same_command(tmp_path):
    out = tmp_path / "vihe-x_none.json"
    out.write_text(json.dumps({"policy": "runs/x", "seed": 7, "overrides": ["a=1"], "mean": 0.5}))
    run_missing_evaluations([(_eval_command("runs/x", out, "a=1"), out)])  # "false" never ran
    assert json.loads(out.read_text())["mean"] == 0.5


def test_a_result_of_another_evaluation_under_the_same_name_stops_the_study(tmp_path, capsys):
    out, other = tmp_path / "vihe-x_none.json", tmp_path / "vihe-x_light.json"
    out.write_text(json.dumps({"policy": "runs/x", "seed": 7, "overrides": [], "mean": 0.5}))
    for cmd, why in (
        (_eval_command("runs/y", out), "policy"),
        (_eval_command("runs/x", out, "a=1"), "overrides"),
        (_eval_command("runs/x", out)[:-4] + ["--seed", "8", "--json", str(out)], "seed"),
    ):
        with pytest.raises(SystemExit) as stop:
            run_missing_evaluations([(_eval_command("runs/x", other), other), (cmd, out)])
        assert stop.value.code == 2 and why in capsys.readouterr().err
        assert not other.exists()  # stopped before running anything


def _checkpoint(folder, value: float) -> None:
    """A checkpoint folder of one tensor filled with ``value``."""
    import torch
    from safetensors.torch import save_file

    folder.mkdir()
    (folder / "config.json").write_text("{}")
    save_file({"w": torch.full((3,), value)}, str(folder / "model.safetensors"), metadata={"format": "pt"})


def test_one_checkpoint_under_two_paths_is_the_same_policy(tmp_path):
    for name in ("run", "shipped", "other"):
        _checkpoint(tmp_path / name, 2.0 if name == "other" else 1.0)
    out = tmp_path / "r.json"
    out.write_text(json.dumps({"policy": str(tmp_path / "run"), "seed": 7, "overrides": []}))
    run_missing_evaluations([(_eval_command(str(tmp_path / "shipped"), out), out)])
    with pytest.raises(SystemExit):
        run_missing_evaluations([(_eval_command(str(tmp_path / "other"), out), out)])


def test_a_report_with_a_digest_matches_by_weights_not_by_name(tmp_path):
    from vihe.checkpoint import policy_digest

    _checkpoint(tmp_path / "run", 2.0)  # new weights
    _checkpoint(tmp_path / "copy", 1.0)  # the old ones
    out = tmp_path / "r.json"
    old = {
        "policy": str(tmp_path / "run"),
        "seed": 7,
        "overrides": [],
        "policy_sha256": policy_digest(tmp_path / "copy"),
    }
    out.write_text(json.dumps(old))
    with pytest.raises(SystemExit):  # the same name, since retrained
        run_missing_evaluations([(_eval_command(str(tmp_path / "run"), out), out)])
    run_missing_evaluations([(_eval_command(str(tmp_path / "copy"), out), out)])  # its weights, another name


def test_require_folders_names_a_missing_folder_and_with_distinct_names_a_shared_name(tmp_path, capsys):
    from benchmarks.common import require_folders

    a, b = tmp_path / "one" / "PlugCharger-v1", tmp_path / "two" / "PlugCharger-v1"
    a.mkdir(parents=True)
    b.mkdir(parents=True)
    require_folders([str(a), str(b)])  # two folders: fine where the report is not keyed by name
    with pytest.raises(SystemExit) as exit_info:
        require_folders([str(a), str(b)], distinct_names=True)
    assert exit_info.value.code == 2 and "different names" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        require_folders([str(a), str(tmp_path / "none")], option="--demos")
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and f"--demos {tmp_path / 'none'}: no such folder" in err
