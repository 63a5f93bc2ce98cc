"""Training throughput of this checkout against an earlier commit, on the same machine in the same
minutes: ``train_throughput.py`` runs alternately in a worktree of ``--before`` and here.

    .venv/bin/python -m experiments.training_speed.throughput_ab --before bbccb27 [--rounds 3] [--json OUT]
        [--variants "" "network.conv_kernel=1"]

``--variants``: override lists (comma-separated; "" is the preset) run on this checkout's side
only, each in its own process after the before side in every round; each gets its own row.

Shared, virtualised CPUs drift by 10-30% over minutes, so a before/after figure from two separate
sittings says little; alternating runs and taking each side's median does. The worktree is made
under a temporary directory and removed afterwards; both sides use this checkout's interpreter.
Results: ``--json`` (default ``experiments/training_speed/results/train_throughput_ab_new.json``; the
stored A/B runs are the ``runs`` of ``results/throughput_ab.json``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import EPISODES, markdown_table, write_json


def run_side(checkout: Path, out: Path, configs: list[str], steps: int, variant: str = "") -> list[dict]:
    command = [
        sys.executable,
        "-m",  # from the checkout's root: its benchmarks package and, first on the path, its src
        "benchmarks.train_throughput",
        "--configs",
        *configs,
        "--precisions",
        "bf16",
        "--steps",
        str(steps),
        "--json",
        str(out),
        *(["--variants", variant] if variant else []),
    ]
    # Both sides read this checkout's episodes (a worktree has no ../shared beside it).
    data = str(EPISODES.parents[2])
    env = {"PYTHONPATH": f"{checkout / 'src'}:{checkout}", "PATH": "/usr/bin:/bin", "VIHE_RLBENCH_DATA": data}
    subprocess.run(command, cwd=checkout, env=env, check=True, stdout=subprocess.DEVNULL)
    rows = json.loads(out.read_text())["rows"]
    if any("synthetic" in str(r.get("data", "")) or not r.get("data") for r in rows):
        raise SystemExit(f"{checkout}: no RLBench episodes at {data}; the sides would time different scenes")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--before", required=True, help="the commit to compare against")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=9)
    parser.add_argument("--configs", nargs="+", default=["cpu-small", "rvt-small"])
    parser.add_argument("--json", default=str(HERE / "results" / "train_throughput_ab_new.json"))
    parser.add_argument("--variants", nargs="+", default=[""], help="override lists of the after side")
    args = parser.parse_args()

    def git(*argv: str) -> str:
        return subprocess.run(["git", *argv], cwd=REPO, capture_output=True, text=True, check=True).stdout

    head, dirty = git("rev-parse", "--short", "HEAD"), git("status", "--porcelain", "src")
    after_label = head.strip() + ("+" if dirty.strip() else "")
    sides = [("before", "")] + [(f"after {v}" if v else "after", v) for v in args.variants]
    runs: dict[str, list[list[dict]]] = {side: [] for side, _ in sides}
    with tempfile.TemporaryDirectory() as tmp:
        worktree = Path(tmp) / "before"
        subprocess.run(["git", "worktree", "add", "--detach", "-q", str(worktree), args.before], cwd=REPO, check=True)
        try:
            for k in range(args.rounds):
                for i, (side, variant) in enumerate(sides):
                    checkout = worktree if side == "before" else REPO
                    rows = run_side(checkout, Path(tmp) / f"side{i}_{k}.json", args.configs, args.steps, variant)
                    runs[side].append(rows)
                    print(
                        f"round {k + 1} {side:6s} "
                        + "  ".join(f"{r['config']} {r['ms_per_step']:.0f} ms" for r in rows),
                        flush=True,
                    )
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=REPO, check=False)
    table = []
    for config in args.configs:
        ms = {side: [r["ms_per_step"] for rows in runs[side] for r in rows if r["config"] == config] for side in runs}
        before = statistics.median(ms["before"])
        for side, variant in sides[1:]:
            first = next(r for r in runs[side][0] if r["config"] == config)
            flops, batch = first["gflop_per_step"], first["batch"]
            after = statistics.median(ms[side])
            table.append(
                {
                    "config": config,
                    "variant": variant,
                    "before_ms": round(before, 1),
                    "after_ms": round(after, 1),
                    "speedup": round(before / after, 2),
                    "batch": batch,
                    "before_samples_per_s": round(1000 * batch / before, 2),
                    "after_samples_per_s": round(1000 * batch / after, 2),
                    "gflop_per_step": flops,
                    "before_runs_ms": ms["before"],
                    "after_runs_ms": ms[side],
                }
            )
    columns = ["config", "variant", "before_ms", "after_ms", "speedup", "after_samples_per_s", "gflop_per_step"]
    print(markdown_table(table, columns))
    write_json(
        args.json,
        {
            "before": args.before,
            "after": after_label,
            "rounds": args.rounds,
            "precision": "bf16",
            "note": "gflop_per_step is the after side's count: FlopCounterMode counts no FLOPs for PyTorch's "
            "CPU flash attention, which the before side used, so its own figure omits attention",
            "rows": table,
            "runs": runs,
        },
    )


if __name__ == "__main__":
    main()
