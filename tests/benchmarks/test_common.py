"""``benchmarks.common``: every result written says where, when and from which commit it came, and
a result is found by its name wherever it lives."""

from __future__ import annotations

import json
import subprocess

from benchmarks.common import REPO, result_path, result_paths, write_json


def test_a_written_result_records_its_commit_machine_and_date_first(tmp_path):
    write_json(tmp_path / "r.json", {"recorded": {"commit": "stale"}, "rows": [1, 2]})
    data = json.loads((tmp_path / "r.json").read_text())
    git = ["git", "rev-parse", "--short", "HEAD"]
    head = subprocess.run(git, cwd=REPO, capture_output=True, text=True, check=True).stdout
    assert list(data) == ["recorded", "rows"] and data["rows"] == [1, 2]
    assert data["recorded"]["commit"].removesuffix("+dirty") == head.strip()  # the stale one replaced
    assert data["recorded"]["date"][:4].isdigit() and "cores" in data["recorded"]["machine"]


def test_results_are_found_by_name_in_benchmarks_and_in_the_studies():
    assert result_path("sim.json") == REPO / "benchmarks" / "results" / "sim.json"
    assert result_path("oracle_precision.json") == (
        REPO / "experiments" / "insertion_precision" / "results" / "oracle_precision.json"
    )
    recipes = [p.name for p in result_paths("recipe_*.json")]
    assert recipes == sorted(recipes) and "recipe_cpu-small_d40_10000.json" in recipes  # benchmarks/results
    assert "recipe_cpu-small_d40.json" in recipes  # experiments/recipe_variants/results
