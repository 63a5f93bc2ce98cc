"""``vihe serve`` (a policy behind the ``vihe/1`` WebSocket protocol, ``vihe.serving``) and
``vihe import rlbench`` (RLBench episodes into the native recording format): the deployment side."""

from __future__ import annotations

import argparse

from vihe.cli.args import add_device, add_token_file, read_token
from vihe.errors import VIHEError


def _cmd_serve(args: argparse.Namespace) -> int:
    import asyncio

    from vihe.policies.factory import make_policy
    from vihe.serving.server import PolicyServer, SafetyLimits

    token = read_token(args.token_file)
    safety = SafetyLimits(args.on_outside, args.max_translation)
    policy = make_policy(args.policy, device=args.device)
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
    p.add_argument("--host", default="127.0.0.1", help="address to bind (beyond the loopback a token is required)")
    p.add_argument("--port", type=int, default=8000, help="port (0: any free one)")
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
    p.set_defaults(func=_cmd_serve)


def _cmd_import(args: argparse.Namespace) -> int:
    from vihe.data.convert import import_rlbench

    written = import_rlbench(
        args.src,
        args.dst,
        frame_stride=args.frame_stride,
        cameras=tuple(args.cameras) if args.cameras else None,
        stopping_delta=args.stopping_delta,
        stopped_buffer=args.stopped_buffer,
    )
    print(f"wrote {len(written)} native episode(s) under {args.dst}")
    return 0


def add_import_command(sub) -> None:
    p = sub.add_parser("import", help="convert episodes into vihe's native recording format")
    formats = p.add_subparsers(dest="format", required=True)
    r = formats.add_parser("rlbench", help="PerAct/RLBench episodes (an episode, task or dataset folder)")
    r.add_argument("src", help="RLBench episodes: an episode, task or dataset folder")
    r.add_argument("dst", help="output folder (the same relative layout)")
    r.add_argument(
        "--frame-stride",
        type=int,
        default=1,
        help="images at every frame (1, default) or at the keyframes and every n-th frame (what training reads)",
    )
    r.add_argument("--cameras", nargs="+", help="a subset of cameras (default: all)")
    r.add_argument("--stopping-delta", type=float, default=0.1, help="keyframe heuristic: joint velocity of a stop")
    r.add_argument("--stopped-buffer", type=int, default=4, help="keyframe heuristic: frames between stops")
    r.set_defaults(func=_cmd_import)
