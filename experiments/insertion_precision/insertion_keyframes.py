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
import json
import tempfile
from pathlib import Path

from benchmarks.common import named_sources, require_folders, write_json
from vihe.checkpoint import resolve_checkpoint, resolve_policy_path, saved_policy_type
from vihe.errors import VIHEError
from vihe.evaluation.offline import evaluate_offline, format_report
from vihe.policies.factory import make_policy
from vihe.training.loop import load_datasets


def training_record(source: str) -> dict:
    """How the checkpoint ``source`` names was trained, as far as it says: its step, the rotation
    reader, where its weights started, and for a run its in-hand turns and any decision weights (a
    run's ``train_config.json``; a shipped policy's ``provenance.json``)."""
    folder = resolve_checkpoint(resolve_policy_path(source))
    config = json.loads((folder / "config.json").read_text())
    network = config.get("network", {})
    default = "pooled" if saved_policy_type(folder) == "vihe" else None  # configs older than the switch
    record: dict = {"rotation_reader": network.get("rotation_reader", default)}
    if folder.name.startswith("step_"):
        record["step"] = int(folder.name.removeprefix("step_"))
    if (folder / "train_config.json").is_file():
        training = json.loads((folder / "train_config.json").read_text()).get("training", {})
        record |= {k: training[k] for k in ("init_from", "init_reshaped", "batch_size", "lr") if k in training}
        if any(w != 1 for w in training.get("decision_weights", [])):
            record["decision_weights"] = training["decision_weights"]
        aug = config.get("augmentation", {})
        if "in_hand_rotation_deg" in aug:
            record["in_hand_turns"] = (
                f"{aug['in_hand_rotation_deg']}° {aug.get('in_hand_rotation_distribution', 'normal')} "
                f"about the {aug.get('in_hand_rotation_frame', 'gripper')}"
            )
    for init in (folder / "init_from.json", folder.parent.parent / "init_from.json"):  # a shipped copy, a run
        if init.is_file():
            counts = json.loads(init.read_text())
            names = ("loaded", "fresh", "reshaped", "widened")  # lists of tensor names
            record["tensors"] = {k: len(counts[k]) for k in names if k in counts}
            break
    if (folder / "provenance.json").is_file():
        provenance = json.loads((folder / "provenance.json").read_text())
        protocol = provenance.get("protocol", {})
        record |= {"step": provenance.get("checkpoint_step"), "tasks": len(protocol.get("tasks", []))}
        record["demos_per_task"] = protocol.get("demos")
    return record


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--policies",
        nargs="+",
        default=["pretrained", "pretrained:rvt"],
        help="SOURCE or NAME=SOURCE (a run, a checkpoint)",
    )
    parser.add_argument("--data", nargs="+", required=True, help="task folders of demonstrations (one row each)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="acting change for every policy"
    )
    parser.add_argument("--json", required=True)
    args = parser.parse_args(argv)
    require_folders(args.data, distinct_names=True)
    sources = named_sources(args.policies)
    trained = {}
    for name, source in sources.items():
        try:
            trained[name] = training_record(source)
        except VIHEError:  # oracle, a policy server: nothing saved to describe
            trained[name] = {}
    reports: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as cache:
        for name, source in sources.items():
            policy = make_policy(source, overrides=args.set)
            for folder in args.data:
                dataset = load_datasets(policy.config, [folder], cache, keyframes_only=True, progress=False)
                report = evaluate_offline(policy, dataset, batch_size=4, progress=False)
                task = Path(folder).name
                print(f"{name} on {task}:\n{format_report(report)}\n", flush=True)
                reports.setdefault(name, {})[task] = report
    write_json(
        args.json,
        {"data": args.data, "sources": sources, "overrides": args.set, "trained": trained, "policies": reports},
    )


if __name__ == "__main__":
    main()
