"""Acting-time decoding switches of one checkpoint, offline: the same weights evaluated on the same
recorded keyframes with each ``--set`` variant (e.g. ``action.translation_decoding=local_mean``),
per stage, one JSON.

    .venv/bin/python -m experiments.rotation_refinement.decoding_offline --policy pretrained \
        --data outputs/recipe/demos/PlugCharger-v1 outputs/recipe/demos/PegInsertionSide-v1 \
        --variant argmax action.translation_decoding=argmax \
        --variant local_mean action.translation_decoding=local_mean

Each ``--data`` folder is evaluated on its own (a task per row). ``--seeds-from N`` keeps only the
episodes generated from seeds N and up (``seed`` in their ``episode.json``): with demonstrations
generated beyond a policy's own (``recipe.py --demos 40`` against a 20-demo policy), the
keyframes it was not trained on. A variant with ``action.test_time_yaws_deg`` adds the ``ensemble``
row (the consensus the policy acts on; the rotation and within columns are of the answer acted on).
Results: ``experiments/rotation_refinement/results/decoding_offline.json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import markdown_table, write_json


def episodes_of(data: str, seeds_from: int | None) -> list:
    """``[data]``, or its vihe episodes generated from seeds >= ``seeds_from``."""
    import json

    if seeds_from is None:
        return [data]
    marked = sorted(Path(data).rglob("episode.json"))
    chosen = [str(m.parent) for m in marked if json.loads(m.read_text()).get("seed", -1) >= seeds_from]
    if not chosen:
        raise SystemExit(f"{data}: no vihe episode of seed >= {seeds_from} ({len(marked)} episodes)")
    return chosen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--data", nargs="+", required=True)
    parser.add_argument(
        "--variant",
        nargs="+",
        action="append",
        required=True,
        metavar=("NAME", "KEY=VALUE"),
        help="a name and its sets",
    )
    parser.add_argument("--seeds-from", type=int, help="only the episodes of seeds >= this (vihe episodes)")
    parser.add_argument("--cache", default=str(REPO / "outputs" / "cache"))
    parser.add_argument("--json", default=str(HERE / "results" / "decoding_offline.json"))
    args = parser.parse_args()

    from vihe.evaluation.offline import evaluate_offline
    from vihe.policies.factory import make_policy
    from vihe.training.loop import load_datasets

    results, table = {"policy": args.policy, "rows": {}}, []
    for name, *sets in args.variant:
        policy = make_policy(args.policy, device="cpu", overrides=sets)
        for data in args.data:
            dataset = load_datasets(policy.config, episodes_of(data, args.seeds_from), args.cache, keyframes_only=True)
            report = evaluate_offline(policy, dataset, batch_size=8)
            results["rows"].setdefault(name, {"set": sets, "data": {}})["data"][data] = report
            answer = "ensemble" if "ensemble" in report else ("stage2" if "stage2" in report else "stage0")
            s = report[answer]
            table.append(
                {
                    "variant": name,
                    "data": Path(data).name,
                    "keyframes": report["samples"],
                    **{
                        f"{k} cm median / mean": (
                            f"{report[k]['trans_err_cm_median']:.2f} / {report[k]['trans_err_cm_mean']:.2f}"
                        )
                        for k in ("stage0", "stage1", "stage2", "ensemble")
                        if k in report
                    },
                    "acted on: deg median / mean": f"{s['rot_err_deg_median']:.1f} / {s['rot_err_deg_mean']:.1f}",
                    "within 1 cm & 10°": f"{s['within_1cm_10deg']:.2f}",
                }
            )
    results["seeds_from"] = args.seeds_from
    write_json(args.json, results)
    columns = list(dict.fromkeys(key for row in table for key in row))
    print(markdown_table([{key: row.get(key, "") for key in columns} for row in table], columns))


if __name__ == "__main__":
    main()
