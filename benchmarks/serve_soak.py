"""Memory of a policy server under ever new instructions: one client sends N requests, each with
an instruction the server has not seen (random words, 20 to 1000 characters), to one ``vihe
serve`` process; its resident memory is sampled as they go. The embedding cache is bounded (by
count and bytes), so memory must level off instead of growing with N.

    .venv/bin/python -m benchmarks.serve_soak [--requests 10000] [--policy tiny|pretrained|RUN] [--json OUT]

``--policy tiny`` (default) serves a small random-weight VIHE, so the run measures the server and
the language path (each new instruction is encoded by MiniLM), not the network's arithmetic.
"""

from __future__ import annotations

import argparse
import secrets
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import RESULTS, markdown_table, write_json
from benchmarks.serve import rss_mb, start_server

WORDS = [
    "open",
    "close",
    "pick",
    "place",
    "the",
    "red",
    "green",
    "blue",
    "top",
    "bottom",
    "drawer",
    "cube",
    "peg",
    "hole",
    "plug",
    "lift",
    "push",
    "pull",
]


def instruction(rng: np.random.Generator, index: int) -> str:
    length = int(rng.integers(20, 1000))
    text = f"{index} " + " ".join(rng.choice(WORDS, size=length // 4))
    return text[:length]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--requests", type=int, default=10_000)
    parser.add_argument("--policy", default="tiny")
    parser.add_argument("--samples", type=int, default=10, help="RSS samples over the run")
    parser.add_argument("--json", default=str(RESULTS / "serve_soak.json"))
    args = parser.parse_args()

    from websockets.sync.client import connect

    from vihe.ports import free_port
    from vihe.serving.codec import packb, unpackb
    from vihe.testing.requests import tiny_policy, valid_request

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        policy_path = args.policy
        if args.policy == "tiny":
            policy = tiny_policy()
            policy.save_pretrained(Path(tmp) / "tiny")
            policy_path, workspace = str(Path(tmp) / "tiny"), policy.config.workspace
        else:
            from vihe.policies.factory import make_policy

            workspace = make_policy(args.policy).config.workspace
        token, port = secrets.token_urlsafe(16), free_port()
        token_file = Path(tmp) / "token"
        token_file.write_text(token)
        server = start_server(policy_path, port, token_file)
        rows, errors, t0 = [], 0, time.perf_counter()
        try:
            request = valid_request(workspace)
            every = max(1, args.requests // args.samples)
            with connect(f"ws://127.0.0.1:{port}", additional_headers={"Authorization": f"Bearer {token}"}) as ws:
                unpackb(ws.recv())  # the server's metadata
                for i in range(args.requests):
                    ws.send(packb({**request, "id": i, "instruction": instruction(rng, i)}))
                    errors += unpackb(ws.recv()).get("type") != "action"
                    if i == 0 or (i + 1) % every == 0:
                        rows.append({"requests": i + 1, "server_rss_mb": round(rss_mb(server.pid), 1)})
                        print(markdown_table(rows[-1:], list(rows[-1])), flush=True)
        finally:
            server.terminate()
            server.wait(10)
    first, last = rows[0]["server_rss_mb"], rows[-1]["server_rss_mb"]
    half = rows[len(rows) // 2]["server_rss_mb"]
    result = {
        "policy": args.policy,
        "requests": args.requests,
        "errors": errors,
        "seconds": round(time.perf_counter() - t0, 1),
        "rows": rows,
        "rss_growth_mb": round(last - first, 1),
        "rss_growth_second_half_mb": round(last - half, 1),
    }
    write_json(args.json, result)
    print(markdown_table(rows, ["requests", "server_rss_mb"]))
    print(
        f"{args.requests} requests, {errors} errors: server RSS {first:.0f} -> {last:.0f} MB "
        f"(second half {last - half:+.1f} MB); wrote {args.json}"
    )


if __name__ == "__main__":
    main()
