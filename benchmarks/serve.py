"""Load on a policy server over loopback: C concurrent clients x M requests against one
``vihe serve`` process (the shipped policy), with faulty clients in between.

    .venv/bin/python -m benchmarks.serve [--clients 1 4 16] [--requests 50] [--cameras 4] \
        [--json benchmarks/results/serve.json]

Each request carries ``--cameras`` of the stored 128 x 128 ManiSkill observation
(``tests/fixtures/pretrained/observation``). Reported per client count: p50/p99 request latency
(client side, send to reply), the server's own inference and total time, throughput, errors
(must be 0), and the server process's resident memory before and after (no growth). Between the
rounds, a client that disconnects mid-frame, one that sends garbage and one with a wrong token.
"""

from __future__ import annotations

import argparse
import secrets
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

from benchmarks.common import markdown_table, write_json
from vihe.ports import free_port

FIXTURE = REPO / "tests" / "fixtures" / "pretrained" / "observation"


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def faults(url: str, port: int, token: str, message: dict) -> list[str]:
    """Misbehaving clients; returns what went wrong (nothing, if the server shrugs them off)."""
    from websockets.sync.client import connect

    from vihe.serving import PolicyClient, ServerError
    from vihe.serving.codec import packb

    problems = []
    raw = socket.create_connection(("127.0.0.1", port), timeout=10)  # disconnect mid-frame
    raw.sendall(
        b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        b"Authorization: Bearer " + token.encode() + b"\r\n\r\n"
    )
    raw.recv(4096)
    raw.sendall(b"\x82\xfe\x10\x00\0\0\0\0partial")
    raw.close()
    with connect(url, additional_headers={"Authorization": f"Bearer {token}"}, max_size=None) as ws:  # garbage
        ws.recv(timeout=30)
        ws.send(b"\xc1\xc1 not msgpack")
        ws.recv(timeout=30)
        silent = packb(message)
        for _ in range(3):  # replies never read
            ws.send(silent)
    try:
        PolicyClient(url, token="wrong")
        problems.append("a wrong token was accepted")
    except ServerError:
        pass
    return problems


def run_round(url: str, token: str, observation, instruction: str, clients: int, requests: int) -> dict:
    from vihe.serving import PolicyClient

    latencies, server_ms, errors = [], [], []
    lock = threading.Lock()

    def client() -> None:
        try:
            with PolicyClient(url, token=token) as c:
                for step in range(requests):
                    t0 = time.perf_counter()
                    p = c.predict(observation, instruction, step=step % 10)
                    dt = (time.perf_counter() - t0) * 1000
                    with lock:
                        latencies.append(dt)
                        server_ms.append((p.timing["infer_ms"], p.timing["total_ms"]))
        except Exception as exc:  # noqa: BLE001 - counted as the benchmark's errors
            with lock:
                errors.append(f"{type(exc).__name__}: {exc}")

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    lat = np.asarray(latencies)
    return {
        "clients": clients,
        "requests": len(latencies),
        "p50_ms": round(float(np.percentile(lat, 50)), 1) if len(lat) else None,
        "p99_ms": round(float(np.percentile(lat, 99)), 1) if len(lat) else None,
        "server_infer_ms_p50": round(float(np.median([s[0] for s in server_ms])), 1) if server_ms else None,
        "server_total_ms_p50": round(float(np.median([s[1] for s in server_ms])), 1) if server_ms else None,
        "throughput_per_s": round(len(latencies) / wall, 2),
        "errors": len(errors),
        "first_error": errors[0] if errors else "",
    }


def start_server(policy: str, port: int, token_file: Path) -> subprocess.Popen:
    """``vihe serve`` of ``policy`` on ``port`` in a process of its own, once it listens."""
    command = [sys.executable, "-m", "vihe.cli", "serve", "--policy", policy, "--port", str(port)]
    server = subprocess.Popen([*command, "--token-file", str(token_file)], stdout=subprocess.PIPE, text=True)
    line = server.stdout.readline()
    if "serving" not in line:
        server.kill()
        raise SystemExit(f"the server did not start: {line!r}")
    return server


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--requests", type=int, default=50)
    parser.add_argument("--cameras", type=int, default=4)
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--json", default=str(REPO / "benchmarks" / "results" / "serve.json"))
    args = parser.parse_args()

    from vihe.data.native import NativeEpisode
    from vihe.data.observation import Observation
    from vihe.serving.client import observation_request

    episode = NativeEpisode(FIXTURE)
    full = episode.observation(0)
    names = list(full.cameras)[: args.cameras]
    observation = Observation(
        cameras={n: full.cameras[n] for n in names},
        gripper_pose=full.gripper_pose,
        gripper_open=full.gripper_open,
        gripper_joint_positions=full.gripper_joint_positions,
    )
    instruction = episode.instructions[0]
    token, port = secrets.token_urlsafe(16), free_port()
    token_file = REPO / "outputs" / "serve-benchmark.token"
    token_file.parent.mkdir(parents=True, exist_ok=True)
    token_file.write_text(token)
    server = start_server(args.policy, port, token_file)
    try:
        url = f"ws://127.0.0.1:{port}"
        warm = run_round(url, token, observation, instruction, 1, 5)  # first inferences allocate
        rows, problems = [], []
        before = rss_mb(server.pid)
        for clients in args.clients:
            row = run_round(url, token, observation, instruction, clients, args.requests)
            row["server_rss_mb"] = round(rss_mb(server.pid), 1)
            rows.append(row)
            print(markdown_table([row], list(row)), flush=True)
            problems += faults(url, port, token, observation_request(observation, instruction, 0))
        after = rss_mb(server.pid)
    finally:
        server.terminate()
        server.wait(10)
        token_file.unlink(missing_ok=True)
    result = {
        "policy": args.policy,
        "cameras": names,
        "image": list(full.cameras[names[0]].rgb.shape),
        "requests_per_client": args.requests,
        "warm_up": warm,
        "rows": rows,
        "server_rss_mb_before": round(before, 1),
        "server_rss_mb_after": round(after, 1),
        "fault_problems": problems,
    }
    write_json(args.json, result)
    columns = ["clients", "requests", "p50_ms", "p99_ms", "server_infer_ms_p50", "throughput_per_s", "errors"]
    print(markdown_table(rows, columns))
    print(f"server RSS {before:.0f} -> {after:.0f} MB; fault problems: {problems or 'none'}; wrote {args.json}")


if __name__ == "__main__":
    main()
