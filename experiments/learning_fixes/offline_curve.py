"""Offline learning curve: every kept checkpoint of a learning-protocol row, evaluated the
protocol's way (``learning_protocol.evaluate_protocol``: the unseen open_drawer episodes 4-5).

Train the row with ``learning_protocol.py --keep-every 200`` (``lr_sweep.py`` does) so its
checkpoints stay, then

    .venv/bin/python -m experiments.learning_fixes.offline_curve --row NAME --run RUN_FOLDER \
        [--results experiments/learning_fixes/results/lr_sweep.json] \
        [--json experiments/learning_fixes/results/offline_curve.json]

Minutes are the row's training minutes pro rata of its steps (the step time is steady after the
data loads). Points already in the JSON are skipped, so it resumes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import write_json
from benchmarks.learning_protocol import evaluate_protocol, protocol_datasets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--row", required=True, help="the row's name in --results")
    parser.add_argument("--run", required=True, help="folder holding checkpoints/step_*")
    parser.add_argument("--results", default=str(HERE / "results" / "lr_sweep.json"))
    parser.add_argument("--json", default=str(HERE / "results" / "offline_curve.json"))
    args = parser.parse_args()

    from vihe.policies.vihe.policy import VIHEPolicy

    row = json.loads(Path(args.results).read_text())["variants"][args.row]
    path = Path(args.json)
    data = json.loads(path.read_text()) if path.is_file() else {"rows": {}}
    entry = data["rows"].setdefault(
        args.row, {"results": Path(args.results).name, "steps": row["steps"], "set": row["set"], "points": {}}
    )
    steps = sorted(Path(args.run, "checkpoints").glob("step_*"))
    if not steps:
        sys.exit(f"{args.run}: no checkpoints/step_* folders")
    datasets = None
    for folder in steps:
        step = int(folder.name.rsplit("_", 1)[-1])
        if str(step) in entry["points"]:
            continue
        policy = VIHEPolicy.from_pretrained(folder)
        datasets = datasets or protocol_datasets(policy.config)  # one row's checkpoints share a config
        report = evaluate_protocol(policy, datasets)
        entry["points"][str(step)] = {
            "minutes": round(row["train_minutes"] * step / row["steps"], 2),
            "keyframes": {k: v for k, v in report.items() if k.startswith("stage")},
            "all_frames": report["all_frames"],
        }
        write_json(path, data)  # after each point: the curve grows even if stopped
        s2 = report["all_frames"]["stage2"]
        print(f"{args.row} step {step}: stage 2 {s2['trans_err_cm_median']:.1f} cm / {s2['rot_err_deg_mean']:.1f} deg")


if __name__ == "__main__":
    main()
