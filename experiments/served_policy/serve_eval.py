"""The real-robot loop end to end: the simulator driven through a policy server, against the same
policy's closed-loop figures in process.

    .venv/bin/python -m experiments.served_policy.serve_eval [--policy pretrained] [--episodes 25] [--seed 100000] \\
        [--max-keyframe-steps 15] [--workers 2] [--tasks ...] \\
        [--reference experiments/recipe_variants/results/recipe_cpu-small.json --reference-key step_4943]

One ``vihe serve --policy P --token-file F`` process; ``--workers`` processes of
``vihe sim eval --policy ws://127.0.0.1:PORT --token-file F`` share the tasks. The report puts
each task's success through the server beside the reference (the recipe's evaluation of the same
policy on the same seeds) and counts the episodes whose record (success, keyposes, planner
failures) is identical. Writes ``experiments/served_policy/results/serve_eval.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import markdown_table, result_path, write_json
from benchmarks.serve import start_server
from vihe.ports import free_port

RECORD_KEYS = ("seed", "success", "keyframe_steps", "failures", "timed_out")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--tasks", nargs="+", help="default: the reference's tasks")
    parser.add_argument("--episodes", type=int, default=25)
    parser.add_argument("--seed", type=int, default=100_000)
    parser.add_argument("--max-keyframe-steps", type=int, default=15)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--reference", default=str(result_path("recipe_cpu-small.json")))
    parser.add_argument("--reference-key", default="step_4943")
    parser.add_argument("--json", default=str(HERE / "results" / "serve_eval.json"))
    args = parser.parse_args()

    reference = json.loads(Path(args.reference).read_text())["evaluations"][args.reference_key]
    if (reference["eval_seed"], reference["max_keyframe_steps"]) != (args.seed, args.max_keyframe_steps):
        raise SystemExit(f"{args.reference} [{args.reference_key}]: another protocol (seed, keyposes)")
    tasks = args.tasks or list(reference["tasks"])
    token, port = secrets.token_urlsafe(16), free_port()
    start = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        token_file = Path(tmp) / "token"
        token_file.write_text(token)
        server = start_server(args.policy, port, token_file)
        try:
            groups = [tasks[i :: args.workers] for i in range(args.workers) if tasks[i :: args.workers]]
            env = {**os.environ, "OMP_NUM_THREADS": "1"}
            clients = []
            for i, group in enumerate(groups):
                out = Path(tmp) / f"eval{i}.json"
                command = [sys.executable, "-m", "vihe.cli", "sim", "eval", "--policy", f"ws://127.0.0.1:{port}"]
                command += ["--token-file", str(token_file), "--tasks", ",".join(group)]
                command += ["--episodes", str(args.episodes), "--seed", str(args.seed)]
                command += ["--max-keyframe-steps", str(args.max_keyframe_steps), "--json", str(out)]
                clients.append((subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL), out))
            served = {}
            for process, out in clients:
                if process.wait() != 0:
                    raise SystemExit(f"vihe sim eval exited {process.returncode}")
                served.update(json.loads(out.read_text())["tasks"])
        finally:
            server.terminate()
            server.wait(10)
    rows = []
    for task in tasks:
        ours, theirs = served[task], reference["tasks"][task]
        same = sum(
            all(a[k] == b[k] for k in RECORD_KEYS) for a, b in zip(ours["records"], theirs["records"], strict=True)
        )
        rows.append(
            {
                "task": task,
                "served": round(ours["success"], 3),
                "in_process": round(theirs["success"], 3),
                "identical_records": f"{same}/{len(ours['records'])}",
                "errors": ours["errors"],
            }
        )
    mean = {k: round(sum(r[k] for r in rows) / len(rows), 3) for k in ("served", "in_process")}
    rows.append({"task": "mean", **mean, "identical_records": "", "errors": sum(r["errors"] for r in rows)})
    result = {
        "policy": args.policy,
        "protocol": {"episodes": args.episodes, "seed": args.seed, "max_keyframe_steps": args.max_keyframe_steps},
        "reference": f"{Path(args.reference).name} [{args.reference_key}]",
        "minutes": round((time.time() - start) / 60, 1),
        "rows": rows,
        "tasks": served,
    }
    write_json(args.json, result)
    print(markdown_table(rows, list(rows[0])))
    print(f"{result['minutes']} min; wrote {args.json}")


if __name__ == "__main__":
    main()
