"""Closed-loop policy benchmark: VIHE (cpu-small) versus the RVT baseline (rvt-small, RVT's
single stage at cpu-small's width) on the same ManiSkill demonstrations, the same training time,
and the same evaluation seeds. Needs the sim extra.

    .venv/bin/python -m experiments.vihe_vs_rvt_equal_time.sim_policies \
        [--tasks ...] [--demos 20] [--train-minutes 20] \
        [--episodes 25] [--configs cpu-small rvt-small] [--out outputs/bench_sim_policies] [--json OUT]

Demonstrations are generated once (resumable) and shared; each configuration trains for
``--train-minutes`` (or ``--steps``, whichever ends first) and is evaluated on seeds
``--eval-seed`` .. ``--eval-seed + --episodes - 1`` of every task.
"""

from __future__ import annotations

import argparse
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import markdown_table, write_json

TASKS = ["PickCube-v1", "PushCube-v1", "StackCube-v1"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=TASKS)
    parser.add_argument("--demos", type=int, default=20, help="demonstrations per task")
    parser.add_argument("--train-minutes", type=float, default=20.0)
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--episodes", type=int, default=25)
    parser.add_argument("--eval-seed", type=int, default=100_000)
    parser.add_argument("--configs", nargs="+", default=["cpu-small", "rvt-small"])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--device", default=None)
    parser.add_argument("--out", default=str(REPO / "outputs" / "bench_sim_policies"))
    parser.add_argument("--json", default=str(HERE / "results" / "sim_policies_new.json"))
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)

    from vihe.sim.evaluate import evaluate
    from vihe.sim.generate import generate
    from vihe.sim.quickstart import train_on_demos

    out = Path(args.out)
    demos = out / "demos"
    generated = generate(args.tasks, args.demos, demos, workers=args.workers)
    rows, results = [], {"demos": generated, "configs": {}}
    for config in args.configs:
        run = out / f"run-{config}"
        trained = train_on_demos(
            config, demos, args.tasks, run, steps=args.steps, max_minutes=args.train_minutes, device=args.device
        )
        report = evaluate(str(run), args.tasks, args.episodes, seed=args.eval_seed, device=args.device)
        for t in report["tasks"].values():
            t.pop("records", None)
        results["configs"][config] = {
            "train_steps": trained.steps,
            "train_minutes": round(trained.seconds / 60, 2),
            "samples_per_second": round(trained.samples_per_second, 2),
            "report": report,
        }
        row = {"config": config, "steps": trained.steps, "minutes": round(trained.seconds / 60, 1)}
        row.update(
            {task.removesuffix("-v1"): f"{t['success']:.2f} ({t['episodes']})" for task, t in report["tasks"].items()}
        )
        row["mean"] = round(report["mean"], 3)
        rows.append(row)
        print(markdown_table(rows, list(rows[0])), flush=True)
        write_json(args.json, results)
    print(f"\n{args.demos} demonstrations per task; success (episodes) per task; wrote {args.json}")


if __name__ == "__main__":
    main()
