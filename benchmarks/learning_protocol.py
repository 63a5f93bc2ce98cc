"""The fixed offline learning protocol: does a change make VIHE learn better?

Train ``cpu-small`` (plus ``--set`` overrides) on RLBench open_drawer episodes 0-3, evaluate the
acting path on the keyframes of the unseen episodes 4-5, and record per-stage errors. Every
variant uses the same data, steps, seed and evaluation, so rows are comparable; results merge
into one JSON keyed by variant name, and a variant already there is skipped (resumable).

    .venv/bin/python benchmarks/learning_protocol.py --variant NAME [--set key=value ...] \
        [--config cpu-small] [--steps 400] [--json benchmarks/results/learning_protocol.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))
sys.path.insert(0, str(REPO))

from benchmarks.common import EPISODES, write_json

TRAIN = [0, 1, 2, 3]
TEST = [4, 5]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", required=True, help="row name in the results")
    parser.add_argument("--config", default="cpu-small")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--train", type=int, nargs="+", default=TRAIN, help="training episode numbers")
    parser.add_argument("--test", type=int, nargs="+", default=TEST, help="evaluation episode numbers")
    parser.add_argument("--out", default=str(REPO / "outputs" / "learning_protocol"))
    parser.add_argument("--json", default=str(REPO / "benchmarks" / "results" / "learning_protocol.json"))
    parser.add_argument("--force", action="store_true", help="rerun a variant already in the results")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)

    from vihe.evaluation.offline import evaluate_offline
    from vihe.policies.vihe.configuration import load_config
    from vihe.training.loop import load_datasets, train

    path = Path(args.json)
    results = json.loads(path.read_text()) if path.is_file() else {"protocol": {}, "variants": {}}
    if args.variant in results["variants"] and not args.force:
        print(f"{args.variant}: already in {path} (--force reruns it)")
        return
    results["protocol"] = {"data": str(EPISODES), "train": args.train, "test": args.test, "steps": args.steps,
                           "evaluation": "keyframe samples of the test episodes, acting path"}
    config = load_config(args.config, args.set)
    run = Path(args.out) / args.variant
    if run.exists():
        import shutil

        shutil.rmtree(run)
    t0 = time.perf_counter()
    summary = train(config, [EPISODES / f"episode{i}" for i in args.train], run, args.steps, progress=False)
    minutes = (time.perf_counter() - t0) / 60
    from vihe.policies.vihe.policy import VIHEPolicy

    policy = VIHEPolicy.from_pretrained(run)
    report = evaluate_offline(policy, load_datasets(policy.config, [EPISODES / f"episode{i}" for i in args.test], None,
                                                    keyframes_only=True, progress=False), progress=False)
    row = {"config": args.config, "set": args.set, "steps": summary.steps, "train_minutes": round(minutes, 2),
           "samples_per_second": round(summary.samples_per_second, 2), "final_loss": summary.final_loss, **report}
    protocol = results["protocol"]
    results = json.loads(path.read_text()) if path.is_file() else {"variants": {}}  # another run may have added rows
    results["protocol"] = protocol
    results["variants"][args.variant] = row
    write_json(path, results)
    stages = [k for k in report if k.startswith("stage")]
    print(f"{args.variant}: " + "  ".join(
        f"{s}: {report[s]['trans_err_cm_median']:.1f} cm / {report[s]['rot_err_deg_mean']:.1f} deg / "
        f"{report[s]['within_1cm_10deg']:.2f}" for s in stages) + f"  ({minutes:.1f} min)")


if __name__ == "__main__":
    main()
