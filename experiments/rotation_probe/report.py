"""The probe's table and learning curves from its result files (``results/probe_*.json``).

.venv/bin/python -m experiments.rotation_probe.report          # prints the table, writes the plot
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def load_rows(folder: Path = RESULTS) -> list[dict]:
    """Finished runs (a stopped run's file holds its curve so far, marked ``partial``)."""
    rows = [json.loads(p.read_text()) for p in sorted(folder.glob("probe_*.json"))]
    return [r for r in rows if not r.get("partial")]


def table(rows: list[dict]) -> str:
    """One line per design at its last evaluation: chained rotation median per stage, stage 2 over
    stage 0, the in-hand stages' reading of their rig's turn against answering no correction."""
    head = (
        "| design | samples | minutes | stage 0 / 1 / 2 rotation median (deg) | stage 2 / stage 0 | "
        "stage 2 translation median (cm) | rig at perturbed truth, stage 1 / 2 (no correction) |"
    )
    lines = [head, "|---|---|---|---|---|---|---|"]
    for row in rows:
        last = row["curve"][-1]
        if "chained" in last:
            c, p = last["chained"], last["at_perturbed_truth"]
            rot = [c[f"stage{s}"]["rotation_median_deg"] for s in range(3)]
            at = [p[f"stage{s}"] for s in (1, 2)]
            turn = " / ".join(
                f"{a['rotation_median_deg']:.1f} ({a['no_correction_rotation_median_deg']:.1f})" for a in at
            )
            lines.append(
                f"| {row['design']} | {last['samples']} | {row['minutes']:.0f} | "
                + " / ".join(f"{r:.1f}" for r in rot)
                + f" | {rot[2] / rot[0]:.2f} | {c['stage2']['translation_median_cm']:.2f} | {turn} |"
            )
        else:
            h = last["held_out"]
            lines.append(
                f"| {row['design']} ({row['regresses']}; {row.get('optimiser', 'AdamW 0.001')}) | {last['samples']} | "
                f"{row['minutes']:.0f} | "
                f"{h['rotation_median_deg']:.1f} | | | |"
            )
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (chained, turn) = plt.subplots(1, 2, figsize=(12, 4.5))
    for row in rows:
        x = [p["samples"] for p in row["curve"]]
        if "chained" in row["curve"][-1]:
            (line,) = chained.plot(x, [p["chained"]["stage0"]["rotation_median_deg"] for p in row["curve"]], ":")
            chained.plot(
                x,
                [p["chained"]["stage2"]["rotation_median_deg"] for p in row["curve"]],
                "-",
                color=line.get_color(),
                label=row["design"],
            )
            turn.plot(
                x,
                [p["at_perturbed_truth"]["stage1"]["rotation_median_deg"] for p in row["curve"]],
                "-",
                color=line.get_color(),
                label=row["design"],
            )
        else:
            y = [p["held_out"]["rotation_median_deg"] for p in row["curve"]]
            axis = chained if row["design"].endswith("stage0") else turn
            axis.plot(x, y, "k--" if axis is chained else "k-.", label=row["design"])
    chained.axhline(rows[0]["scene_blind_rotation_median_deg"], color="grey", lw=0.8, label="scene-blind answer")
    chained.set(
        xlabel="training samples",
        ylabel="held-out rotation error, median (deg)",
        title="acting (chained): stage 0 dotted, stage 2 solid",
    )
    turn.set(
        xlabel="training samples",
        ylabel="error with the stage-1 rig at the perturbed truth (deg)",
        title="reading the in-hand rig's turn",
    )
    for axis in (chained, turn):
        axis.set_ylim(bottom=0)
        axis.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--plot", default=str(RESULTS / "probe_curves.png"))
    args = parser.parse_args()
    rows = load_rows()
    print(table(rows))
    plot(rows, Path(args.plot))


if __name__ == "__main__":
    main()
