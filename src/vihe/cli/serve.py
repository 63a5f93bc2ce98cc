"""``vihe serve``: a policy behind the ``vihe/1`` WebSocket protocol (``vihe.serving``), the
deployment side."""

from __future__ import annotations

import argparse

from vihe.cli.args import add_device, add_listen_address, add_set, add_token_file, read_token
from vihe.errors import VIHEError


def _cmd_serve(args: argparse.Namespace) -> int:
    import asyncio
    import math

    from vihe.policies.factory import make_policy
    from vihe.serving.server import LOOPBACK, PolicyServer, SafetyLimits

    # every argument is checked before the model loads (seconds, and a wrong port would fail only then)
    if not 0 <= args.port <= 65535:
        raise VIHEError(f"--port: expected 0 to 65535 (0: any free port), got {args.port}")
    if not (math.isfinite(args.max_message_mb) and args.max_message_mb > 0):
        raise VIHEError(f"--max-message-mb: expected a finite number > 0, got {args.max_message_mb}")
    if args.max_translation is not None and not math.isfinite(args.max_translation):
        raise VIHEError(f"--max-translation: expected finite metres > 0, got {args.max_translation}")
    token = read_token(args.token_file)
    safety = SafetyLimits(args.on_outside, args.max_translation)
    if args.host not in LOOPBACK and not token:
        raise VIHEError(f"--host {args.host}: serving beyond this machine needs a token (--token-file)")
    policy = make_policy(args.policy, device=args.device, overrides=args.set)
    server = PolicyServer(policy, str(args.policy), args.host, args.port, token, args.max_message_mb, safety)

    async def run() -> None:
        try:
            task = await server.start()
        except OSError as exc:  # the port is taken, the address is wrong
            reason = exc.strerror or exc
            raise VIHEError(f"--host {args.host} --port {args.port}: cannot listen ({reason})") from exc
        auth = "token required" if token else "no token (loopback only)"
        where = f"{args.host}:{server.port}"
        print(f"serving {args.policy} on ws://{where} ({auth}); health: http://{where}/healthz", flush=True)
        await task

    try:
        asyncio.run(run())
    except KeyboardInterrupt:
        print(f"stopped after {server.served} requests")
    return 0


def add_serve_command(sub) -> None:
    p = sub.add_parser("serve", help="serve a policy over WebSocket (msgpack, protocol vihe/1) to a robot")
    p.add_argument("--policy", required=True, help="pretrained[:<name>], a run folder or a checkpoint folder")
    add_listen_address(
        p,
        8000,
        host_help="address to bind (beyond the loopback a token is required)",
        port_help="port (0: any free one)",
    )
    add_token_file(p, "a file holding the token clients must present (Authorization: Bearer <token>)")
    p.add_argument("--max-message-mb", type=float, default=64.0, help="larger frames close with code 1009")
    p.add_argument(
        "--on-outside",
        choices=("clamp", "refuse"),
        default="clamp",
        help="an action outside the workspace: clamp it onto the workspace (default) or refuse the request",
    )
    p.add_argument("--max-translation", type=float, help="metres an action may move from the current gripper pose")
    add_device(p)
    add_set(p, help="policy config override for acting, e.g. data.outlier_voxel=0.01 (repeatable)")
    p.set_defaults(func=_cmd_serve)
