"""Why does a window reader read its rig's turn worse at its own decoded position than at the truth?

A policy the probe trained (``probe.py --save-policy``) answers held-out scenes with each in-hand rig at
the perturbed truth (the probe's rigs, replayed in every pass) and its windows

* ``decoded``: at the stage's own decoded position (as it acts),
* ``truth``: at the true position,
* ``random_direction``: at the truth moved by exactly as far as the decoded position errs, per scene
  and stage, in a random direction.

If the third reads like the first, the length of the offset is what costs (a reader that tolerates no
shift); if it reads like the second, where the decoded position lands does (it errs towards places that
mislead the reader, or on the scenes that are hard anyway). The random direction is isotropic in 3D:
where decoded errors lean along some views' depth (which moves no window of those views), the
control moves those views' windows more, so "length" here includes how an offset projects. Per
stage: medians, and medians by the decoded offset's 3D length in pixel lengths of the stage's views.

    .venv/bin/python -m experiments.rotation_probe.decoded_offsets --policy outputs/probe/policy_window_own_position \\
        --eval-data outputs/insertion/demos70000/PlugCharger-v1 outputs/insertion/demos71000/PlugCharger-v1 \\
        --json experiments/rotation_probe/results/decoded_offsets_window_own_position.json
"""

from __future__ import annotations

import argparse
import tempfile

import torch

from benchmarks.common import require_folders, write_json
from experiments.rotation_probe.probe import (
    EVAL_SEED,
    DemonstrationScenes,
    HeldOutRigs,
    held_out_inputs,
    pose_errors,
    random_directions,
)
from vihe.errors import VIHEError
from vihe.policies.vihe.policy import VIHEPolicy

Tensor = torch.Tensor

PASSES = ("decoded", "truth", "random_direction")
BANDS_PX = ((0.0, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, float("inf")))
"""The decoded offset's length bands (pixels of the stage's views) the medians are split by."""


def offset_study(policy: VIHEPolicy, scenes: list[dict]) -> dict:
    """Per in-hand stage and scene: the decoded offset (pixels of the stage's views), the offset the
    ``random_direction`` pass read at, and the rotation error (degrees) of each pass (module
    docstring). ``-> {"stage<s>": {"offset_px": [...], "random_offset_px": [...], "<pass>": [...]}}``."""
    policy.eval()
    cfg = policy.config
    stages, S = cfg.num_stages, cfg.rig.image_size
    out = {f"stage{s}": {k: [] for k in ("offset_px", "random_offset_px", *PASSES)} for s in range(1, stages)}
    with torch.no_grad():
        for i, b in enumerate(scenes):
            truth = b["pose"][:, :3]
            args, rigs = held_out_inputs(policy, b), HeldOutRigs(policy, b["pose"], i)
            decoded = policy.run_stages(*args, rigs.place)
            at_truth = policy.run_stages(*args, rigs.replay, target_position=truth)
            lengths = {r.stage: (r.pose[:, :3] - truth).norm(dim=1) for r in decoded}
            direction = random_directions(truth.shape[0], EVAL_SEED + 11 * i + 5)
            used: dict[int, Tensor] = {}

            def moved(stage, half, _decoded, used=used, lengths=lengths, direction=direction, truth=truth):
                used[stage] = truth + direction * lengths[stage][:, None]
                return used[stage]

            randomised = policy.run_stages(*args, rigs.replay, target_position=moved)
            for s in range(1, stages):
                pixel = 2.0 * decoded[s].half_size / S
                entry = out[f"stage{s}"]
                entry["offset_px"] += (lengths[s] / pixel).tolist()
                entry["random_offset_px"] += ((used[s] - truth).norm(dim=1) / pixel).tolist()
                for name, results in zip(PASSES, (decoded, at_truth, randomised)):
                    entry[name] += pose_errors(results[s].pose, b["pose"])["rotation_deg"].tolist()
    return out


def summary(per_scene: dict) -> dict:
    """Medians of every pass per stage, over all scenes and per band of the decoded offset."""
    result = {}
    for stage, entry in per_scene.items():
        offset = torch.tensor(entry["offset_px"])
        row = {"scenes": len(offset), "offset_median_px": round(float(offset.quantile(0.5)), 2)}
        row.update({f"{p}_median_deg": round(float(torch.tensor(entry[p]).quantile(0.5)), 2) for p in PASSES})
        bands = {}
        for low, high in BANDS_PX:
            chosen = (offset >= low) & (offset < high)
            if chosen.any():
                bands[f"{low:g}-{high:g}px"] = {
                    "scenes": int(chosen.sum()),
                    **{p: round(float(torch.tensor(entry[p])[chosen].quantile(0.5)), 2) for p in PASSES},
                }
        row["by_offset"] = bands
        result[stage] = row
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", required=True, help="a policy probe.py --save-policy wrote")
    parser.add_argument("--eval-data", nargs="+", required=True, help="held-out demonstrations")
    parser.add_argument("--decision", type=int, default=0)
    parser.add_argument(
        "--set", action="append", default=[], help="acting overrides (e.g. action.translation_decoding=local_mean)"
    )
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--json", required=True)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    require_folders(args.eval_data, "--eval-data")
    try:
        policy = VIHEPolicy.from_pretrained(args.policy, overrides=args.set)
    except VIHEError as exc:
        parser.error(str(exc))
    if not policy.config.reads_at_position():
        parser.error(f"--policy {args.policy}: its heads read at no position (no window reader, no location weights)")
    with tempfile.TemporaryDirectory() as cache:
        try:
            scenes = DemonstrationScenes(policy.config, args.eval_data, args.decision, cache).held_out()
        except VIHEError as exc:
            parser.error(str(exc))
        per_scene = offset_study(policy, scenes)
    report = {"policy": args.policy, "overrides": args.set, "eval_data": args.eval_data, "decision": args.decision}
    report |= {"summary": summary(per_scene), "per_scene": per_scene}
    write_json(args.json, report)
    for stage, row in report["summary"].items():
        print(stage, {k: v for k, v in row.items() if k != "by_offset"})
        for band, values in row["by_offset"].items():
            print("  ", band, values)


if __name__ == "__main__":
    main()
