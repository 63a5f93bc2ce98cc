"""How precise must a keyframe policy be? The oracle (the expert's keyposes replayed through our
executor) with its keyposes rounded as a policy's action classes round them: rotations to
extrinsic-xyz Euler classes of a given width in the world frame (stage 0's 5 degrees; a finer
class width for comparison), positions to a world-aligned grid of a given cell (stage 2 of
``cpu-small``: 0.25 m over 48 candidates = 5.2 mm). Every other part of the episode is the
oracle's, so the drop from the exact row is what the rounding alone costs.

    .venv/bin/python -m experiments.insertion_precision.oracle_precision [--tasks PegInsertionSide-v1 PlugCharger-v1] \
        [--episodes 20] [--rows exact rot5 ...] [--json OUT]

Results: ``experiments/insertion_precision/results/oracle_precision.json`` (rows are added to the file as they finish;
a row already there for the same tasks and seeds is skipped).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import markdown_table, write_json
from vihe.sim.oracle import OraclePolicy

ROWS = {
    "exact": (0.0, 0.0),
    "rot5": (5.0, 0.0),
    "rot2.5": (2.5, 0.0),
    "rot1.25": (1.25, 0.0),
    "cell5.2mm": (0.0, 0.25 / 48),
    "cell2.6mm": (0.0, 0.25 / 96),
    "rot5+cell5.2mm": (5.0, 0.25 / 48),
}
"""Row name -> (rotation class width in degrees, position cell in metres); 0 = exact."""


class RoundedOracle(OraclePolicy):
    """:class:`OraclePolicy` whose keyposes are rounded to rotation classes and a position grid."""

    def __init__(self, rotation_deg: float, cell_m: float) -> None:
        super().__init__("object")
        self.rotation_deg, self.cell_m = rotation_deg, cell_m
        self.name = f"oracle rounded to {rotation_deg} deg, {cell_m * 1e3:.1f} mm"

    def predict(self, observation, instruction: str, step: int | None = None):
        import torch

        from vihe.geometry.se3 import bins_to_quat, quat_to_bins

        action = super().predict(observation, instruction, step)
        if action is None:
            return None
        pose = np.array(action.pose, dtype=np.float64)
        if self.rotation_deg:
            bins = quat_to_bins(torch.as_tensor(pose[3:]), self.rotation_deg)
            pose[3:] = bins_to_quat(bins, self.rotation_deg).double().numpy()
        if self.cell_m:
            pose[:3] = (np.round(pose[:3] / self.cell_m - 0.5) + 0.5) * self.cell_m  # cell centres
        return dataclasses.replace(action, pose=pose)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["PegInsertionSide-v1", "PlugCharger-v1"])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rows", nargs="+", choices=list(ROWS), default=list(ROWS))
    parser.add_argument("--json", default=str(HERE / "results" / "oracle_precision.json"))
    args = parser.parse_args()

    from vihe.sim.runner import EnvRunner

    path = Path(args.json)
    results = json.loads(path.read_text()) if path.is_file() else {"rows": {}}
    protocol = {"tasks": args.tasks, "episodes": args.episodes, "seed": args.seed}
    for name in args.rows:
        if results["rows"].get(name, {}).get("protocol") == protocol:
            print(f"{name}: done")
            continue
        rotation_deg, cell_m = ROWS[name]
        report = EnvRunner(args.tasks, args.episodes, seed=args.seed).run(RoundedOracle(rotation_deg, cell_m))
        results["rows"][name] = {
            "protocol": protocol,
            "rotation_class_deg": rotation_deg,
            "position_cell_m": cell_m,
            "tasks": {t: {k: v for k, v in e.items() if k != "records"} for t, e in report["tasks"].items()},
        }
        write_json(path, results)
        print(f"{name}: " + ", ".join(f"{t} {e['success']:.2f}" for t, e in report["tasks"].items()), flush=True)
    table = [
        {"row": name, **{t: f"{e['success']:.2f} ({e['episodes']})" for t, e in row["tasks"].items()}}
        for name, row in results["rows"].items()
    ]
    print(markdown_table(table, list(table[0])))


if __name__ == "__main__":
    main()
