"""Simulation benchmark: expert success and time, demonstration generation per episode,
observation rendering per frame (stock vs low-poly arm), executor time per keypose, and oracle
success per task. Needs the sim extra (and software Vulkan without a GPU).

    .venv/bin/python -m benchmarks.sim [--tasks ...] [--episodes 25] [--oracle-frame object|tcp] [--json OUT]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

from benchmarks.common import markdown_table, write_json
from vihe.sim.maniskill import TASKS


def render_ms(task: str, lowpoly: bool, repeats: int = 5) -> float:
    from vihe.sim.maniskill import make_env

    env = make_env(task, lowpoly_robot=lowpoly)
    env.reset(seed=0)
    base = env.unwrapped
    base.get_obs(unflattened=True)
    t0 = time.perf_counter()
    for _ in range(repeats):
        base.get_obs(unflattened=True)
    env.close()
    return (time.perf_counter() - t0) / repeats * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--episodes", type=int, default=25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--oracle-frame",
        choices=("object", "tcp"),
        default="object",
        help="held-object keyframes as object poses (default) or verbatim TCP poses",
    )
    parser.add_argument("--json", default=str(REPO / "benchmarks" / "results" / "sim.json"))
    args = parser.parse_args()

    from vihe.sim.evaluate import evaluate

    report = evaluate(
        "oracle",
        args.tasks,
        args.episodes,
        seed=args.seed,
        image_size=128,
        progress=True,
        oracle_frame=args.oracle_frame,
    )
    rows = []
    for task, t in report["tasks"].items():
        recs = [r for r in t["records"] if r.get("expert_success")]
        rows.append(
            {
                "task": task,
                "oracle_success": round(t["success"], 3),
                "oracle_episodes": t["episodes"],
                "expert_success": round(t["expert_success"], 3),
                "seeds": t["seeds"],
                "oracle_s_per_episode": round(float(np.mean([r["seconds"] for r in recs])), 3) if recs else None,
                "planning_ms_per_keypose": round(float(np.mean([r["planning_ms"] for r in recs])), 2) if recs else None,
                "failure_causes": ", ".join(f"{n} {c}" for c, n in t["failure_causes"].items()) or "-",
                "failed_seeds": [r["seed"] for r in recs if not r.get("success")],
            }
        )
    stock, low = render_ms(args.tasks[0], False), render_ms(args.tasks[0], True)
    print()
    print(markdown_table(rows, list(rows[0])))
    print(
        f"\nobservation (4 cameras + wrist, 128 px) on {args.tasks[0]}: stock arm {stock:.0f} ms, "
        f"low-poly arm {low:.0f} ms"
    )
    write_json(
        args.json,
        {
            "rows": rows,
            "render_ms": {"stock": stock, "lowpoly": low},
            "seed": args.seed,
            "oracle_frame": args.oracle_frame,
        },
    )


if __name__ == "__main__":
    main()
