"""What every section shares: where the results are, how one is read, success rates with their
95% intervals, and a recipe's training minutes and shipped evaluation."""

from __future__ import annotations

import json
import math
from pathlib import Path

from benchmarks.common import REPO, RESULTS, result_path, result_paths

__all__ = ["REPO", "RESULTS", "result_path", "result_paths"]


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score 95% interval of a binomial proportion (sound at 0 and n, unlike the normal one)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def rate(entry: dict) -> str:
    n = entry["episodes"]
    k = round(entry["success"] * n)
    lo, hi = wilson(k, n)
    return f"{entry['success']:.2f} [{lo:.2f}, {hi:.2f}] ({k}/{n})"


def load(name: str) -> dict | None:
    path = result_path(name)
    return json.loads(path.read_text()) if path.is_file() else None


def expert_evaluation(recipes) -> dict:
    """The expert on the recipe's evaluation seeds (``recipe.py --oracle``), from any recipe that ran it."""
    return next((r["evaluations"]["oracle"] for r in recipes if "oracle" in r.get("evaluations", {})), {})


def training_minutes(recipe: dict) -> float:
    """Minutes a recipe trained: ``active_minutes`` where ``experiments/recipe_variants/training_minutes.py``
    measured them (a sitting that was paused), else the sittings' wall-clock minutes."""
    return sum(t.get("active_minutes", t["minutes"]) for t in recipe.get("training", []))


def provenance_evaluation(prov: dict) -> tuple[str, str, dict, dict | None]:
    """Where a shipped policy's ``provenance.json`` says it was evaluated: ``(recipe JSON path,
    evaluation key, the recipe's results, the evaluation or None)``. ``scripts/ship.py`` names
    both; older provenance gives the recipe command that shipped it."""
    import shlex

    if "results" in prov:
        json_path, key = prov["results"], prov["evaluation_key"]
    else:
        argv = shlex.split(prov["command"])
        config = prov["protocol"]["config"]
        json_path = argv[argv.index("--json") + 1] if "--json" in argv else f"benchmarks/results/recipe_{config}.json"
        key = f"step_{prov['checkpoint_step']}" + "".join(f"+{o}" for o in prov.get("acting", []))
    path = REPO / json_path
    if not path.is_file():  # results may have moved into experiments/ since
        path = result_path(Path(json_path).name)
    recipe = json.loads(path.read_text())
    shown = path.relative_to(REPO).as_posix() if path.is_relative_to(REPO) else str(path)
    return shown, key, recipe, recipe.get("evaluations", {}).get(key)
