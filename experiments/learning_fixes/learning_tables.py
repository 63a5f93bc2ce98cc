"""Markdown tables of the learning-protocol results (the README's tables are this output).

    .venv/bin/python -m experiments.learning_fixes.learning_tables [benchmarks/results/learning_protocol.json ...]

Per row and stage: median translation error (cm) / mean rotation error (degrees), on the test
episodes' keyframe decisions and on every sample start of them (more decisions, less noise).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
DEFAULT = [
    REPO / "benchmarks" / "results" / "learning_protocol.json",
    REPO / "benchmarks" / "results" / "learning_protocol_1200.json",
]


def cell(report: dict, stage: str) -> str:
    if stage not in report:
        return ""
    s = report[stage]
    return f"{s['trans_err_cm_median']:.1f} / {s['rot_err_deg_mean']:.1f}"


def table(path: Path) -> str:
    data = json.loads(path.read_text())
    p = data["protocol"]
    lines = [
        f"{path.name}: {p['steps']} steps, train episodes {p['train']}, test {p['test']}",
        "",
        "| row | code | train min | keyframes: stage 0 | stage 1 | stage 2 | all starts: stage 0 | stage 1 | stage 2 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in data["variants"].items():
        if name.startswith(("sanity", "before-sanity")):
            continue
        every = row.get("all_frames", {})
        n = f" ({every['samples']})" if every else ""
        minutes = f"{row['train_minutes']:.1f}" if row.get("train_minutes") is not None else "(same weights)"
        lines.append(
            f"| {name} | {row.get('code', '')} | {minutes} | "
            + " | ".join(cell(row, f"stage{s}") for s in range(3))
            + " | "
            + " | ".join(cell(every, f"stage{s}") + (n if s == 0 and every else "") for s in range(3))
            + " |"
        )
    return "\n".join(lines)


def main() -> None:
    paths = [Path(p) for p in sys.argv[1:]] or [p for p in DEFAULT if p.is_file()]
    print("\n\n".join(table(p) for p in paths))


if __name__ == "__main__":
    main()
