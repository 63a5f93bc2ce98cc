"""Per-stage errors of trained policies on the keyframes of insertion demonstrations they were not
trained on (``vihe evaluate-offline`` per policy and task folder, in one result file).

    .venv/bin/vihe sim generate --tasks PegInsertionSide-v1,PlugCharger-v1 --episodes 12 --seed 50000 \\
        --frame-stride 0 --out outputs/insertion/demos
    .venv/bin/python -m experiments.insertion_precision.insertion_keyframes --policies pretrained pretrained:rvt \\
        --data outputs/insertion/demos/PegInsertionSide-v1 outputs/insertion/demos/PlugCharger-v1 \\
        --json experiments/insertion_precision/results/insertion_keyframes_offline.json
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from benchmarks.common import require_folders, write_json
from vihe.evaluation.offline import evaluate_offline, format_report
from vihe.policies.factory import make_policy
from vihe.training.loop import load_datasets


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--policies",
        nargs="+",
        default=["pretrained", "pretrained:rvt"],
        help="SOURCE or NAME=SOURCE (a run, a checkpoint)",
    )
    parser.add_argument("--data", nargs="+", required=True, help="task folders of demonstrations (one row each)")
    parser.add_argument("--json", required=True)
    args = parser.parse_args(argv)
    require_folders(args.data)
    sources = dict(item.partition("=")[::2] if "=" in item else (item, item) for item in args.policies)
    reports: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as cache:
        for name, source in sources.items():
            policy = make_policy(source)
            for folder in args.data:
                dataset = load_datasets(policy.config, [folder], cache, keyframes_only=True, progress=False)
                report = evaluate_offline(policy, dataset, batch_size=4, progress=False)
                task = Path(folder).name
                print(f"{name} on {task}:\n{format_report(report)}\n", flush=True)
                reports.setdefault(name, {})[task] = report
    write_json(args.json, {"data": args.data, "sources": sources, "policies": reports})


if __name__ == "__main__":
    main()
