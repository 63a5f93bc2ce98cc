"""Ship a trained policy: copy the checkpoint a recipe evaluated into ``src/vihe/pretrained/<name>/``
(what ``--policy pretrained[:name]`` loads), with ``provenance.json``: the recipe, its data, its
training, the evaluation and the commands that remake it.

    .venv/bin/python scripts/ship.py benchmarks/results/recipe_cpu-small.json --name vihe \
        [--evaluation "step_10000+action.test_time_yaws_deg=[-20,-10,10,20]"] [--pretrained-dir DIR]

``--evaluation`` names one of the results' evaluations (default: the latest step's, with any
acting changes); those acting changes (``benchmarks/recipe.py --act-set``) are written into the
shipped ``config.json``, so the shipped policy acts by default as it was measured. Afterwards
refreeze the reference answers: ``.venv/bin/python scripts/freeze_reference.py``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def fail(message: str) -> None:
    print(f"ship: {message}", file=sys.stderr)
    raise SystemExit(2)


def pick_evaluation(results: dict, key: str | None) -> str:
    """``key``, or the evaluation of the highest step (an acting-change one before the plain one)."""
    evaluations = {k: v for k, v in results.get("evaluations", {}).items() if k.startswith("step_")}
    if not evaluations:
        fail("the results hold no evaluated checkpoint")
    if key is None:
        key = max(evaluations, key=lambda k: (int(k.split("+")[0].removeprefix("step_")), "+" in k))
    if key not in evaluations:
        fail(f"no evaluation {key!r} (have: {', '.join(evaluations)})")
    return key


def provenance(results_path: Path, results: dict, key: str, argv: list[str]) -> dict:
    evaluation = results["evaluations"][key]
    if "checkpoint" not in evaluation:
        fail(f"{results_path}: evaluation {key!r} does not say which checkpoint it ran (recorded by older recipes)")
    git = ["git", "rev-parse", "--short", "HEAD"]
    commit = subprocess.run(git, cwd=REPO, capture_output=True, text=True, check=False)
    demos = results.get("demos", {})
    return {
        "command": shlex.join(["python", "scripts/ship.py", *argv]),
        "results": results_path.resolve().relative_to(REPO).as_posix()
        if results_path.resolve().is_relative_to(REPO)
        else str(results_path),
        "evaluation_key": key,
        "code": commit.stdout.strip(),
        "checkpoint_step": int(key.split("+")[0].removeprefix("step_")),
        "acting": evaluation.get("acting", []),
        "protocol": results["protocol"],
        "demos": {t: {k: v for k, v in d.items() if k != "records"} for t, d in demos.items()},
        **(
            {
                "perturbed_demos": {
                    t: {k: v for k, v in d.items() if k != "records"} for t, d in results["perturbed_demos"].items()
                }
            }
            if "perturbed_demos" in results
            else {}
        ),
        "training": results.get("training", []),
        "evaluation": {t: {"success": r["success"], "episodes": r["episodes"]} for t, r in evaluation["tasks"].items()},
        "eval_seed": evaluation["eval_seed"],
        "reproduce": results.get("reproduce", {}),
    }


def ship(checkpoint: Path, target: Path, record: dict) -> Path:
    """Copy ``checkpoint``'s weights and config (with ``record["acting"]`` applied) into ``target``."""
    from vihe.config import save_json
    from vihe.io import write_json
    from vihe.policies.vihe.configuration import load_saved_config

    target.mkdir(parents=True, exist_ok=True)
    tmp = target / ".model.safetensors.tmp"
    shutil.copyfile(checkpoint / "model.safetensors", tmp)
    tmp.replace(target / "model.safetensors")
    save_json(load_saved_config(checkpoint / "config.json", record["acting"]), target / "config.json")
    write_json(target / "provenance.json", record)
    return target


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, help="a recipe's results JSON (benchmarks/recipe.py --json)")
    parser.add_argument("--name", required=True, help="the shipped name: `pretrained:<name>`")
    parser.add_argument("--evaluation", default=None, help="the evaluation to ship (default: the latest step's)")
    parser.add_argument("--pretrained-dir", type=Path, default=REPO / "src" / "vihe" / "pretrained")
    args = parser.parse_args(argv)
    if not args.name.replace("-", "").replace("_", "").isalnum():
        fail(f"--name {args.name!r}: letters, digits, - and _ only (it becomes a folder)")
    try:
        results = json.loads(args.results.read_text())
    except (OSError, ValueError) as exc:
        fail(f"{args.results}: {exc}")
    key = pick_evaluation(results, args.evaluation)
    record = provenance(args.results, results, key, argv)
    checkpoint = Path(results["evaluations"][key]["checkpoint"])
    if not (checkpoint / "model.safetensors").is_file():
        fail(f"{checkpoint}: the evaluated checkpoint is gone (no model.safetensors)")
    print(f"shipped {checkpoint} -> {ship(checkpoint, args.pretrained_dir / args.name, record)}")


if __name__ == "__main__":
    main()
