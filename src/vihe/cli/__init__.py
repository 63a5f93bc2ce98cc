"""The ``vihe`` command line: parse, call the library, print. No logic lives here.

One module per group of subcommands, each adding its parsers (``add_*_command``): ``data``
(inspect, import), ``render``, ``quickstart``, ``policy`` (train, evaluate-offline, predict),
``sim``, ``serve``, ``view``; ``args`` holds the arguments several of them share.
"""

from __future__ import annotations

import argparse
import sys

from vihe.cli.data import add_import_command, add_inspect_command
from vihe.cli.policy import add_policy_commands
from vihe.cli.quickstart import add_quickstart_command
from vihe.cli.render import add_render_command
from vihe.cli.serve import add_serve_command
from vihe.cli.sim import add_sim_commands
from vihe.cli.view import add_view_command
from vihe.errors import VIHEError


def build_parser() -> argparse.ArgumentParser:
    from vihe import __version__

    parser = argparse.ArgumentParser(prog="vihe", description="VIHE policies: data, rendering, training, evaluation.")
    parser.add_argument("--version", action="version", version=f"vihe {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    # The order of `vihe --help`.
    add_inspect_command(sub)
    add_render_command(sub)
    add_quickstart_command(sub)
    add_policy_commands(sub)
    add_sim_commands(sub)
    add_serve_command(sub)
    add_import_command(sub)
    add_view_command(sub)
    return parser


# Library parameters set from a flag of another name (the flag is --<dest with dashes>).
DEST_OF_PARAM = {"overrides": "set"}


def flag_message(exc: VIHEError, args: argparse.Namespace) -> str:
    """The error as the command line says it: a message that starts with a library parameter
    this command sets from a flag starts with that flag instead."""
    message, param = str(exc), getattr(exc, "param", None)
    dest = DEST_OF_PARAM.get(param, param)
    if param and hasattr(args, dest) and message.startswith(param):
        return "--" + dest.replace("_", "-") + message[len(param) :]
    return message


def main(argv: list[str] | None = None) -> int:
    import logging

    # The library logs (vihe.*); the command line shows its notes as plain lines on stderr.
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except VIHEError as exc:
        print(f"vihe {args.command}: error: {flag_message(exc, args)}", file=sys.stderr)
        return 2
