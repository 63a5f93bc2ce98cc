"""Command-line arguments several ``vihe`` commands share, defined once."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def task_list(text: str) -> list[str]:
    """``"PickCube-v1, PushCube-v1"`` -> the task ids (comma-separated, blanks ignored)."""
    tasks = [t.strip() for t in text.split(",") if t.strip()]
    if not tasks:
        raise argparse.ArgumentTypeError(f"expected comma-separated task ids, got {text!r}")
    return tasks


def add_set(parser, help: str = "override a config key, e.g. training.lr=3e-4 (repeatable)") -> None:
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=help)


def add_token_file(parser, help: str) -> None:
    parser.add_argument("--token-file", help=help)


def read_token(path: str | None) -> str | None:
    """The token in file ``path`` (surrounding whitespace dropped); None without a path."""
    from pathlib import Path

    from vihe.errors import VIHEError

    if path is None:
        return None
    file = Path(path)
    if not file.is_file():
        raise VIHEError(f"--token-file {path}: no such file")
    token = file.read_text().strip()
    if not token or any(c.isspace() for c in token):
        raise VIHEError(f"--token-file {path}: expected one token with no spaces, got {len(token)} characters")
    return token


def add_device(parser, default: str | None = None) -> None:
    where = default or "cuda when available, else cpu"
    parser.add_argument("--device", default=default, help=f"torch device, e.g. cpu or cuda (default: {where})")


def add_tasks(parser, default: str | None = None, help: str = "comma-separated ManiSkill task ids") -> None:
    if default is None:
        parser.add_argument("--tasks", type=task_list, required=True, help=f"{help}, e.g. PickCube-v1,StackCube-v1")
    else:
        parser.add_argument("--tasks", type=task_list, default=task_list(default), help=f"{help} (default {default})")


def add_checkpoint(parser) -> None:
    """``--policy`` (alias ``--checkpoint``): a saved VIHE policy, into ``args.checkpoint``."""
    parser.add_argument(
        "--policy",
        "--checkpoint",
        dest="checkpoint",
        required=True,
        help="a run folder, a checkpoint folder, pretrained (the shipped VIHE) or pretrained:<name> (e.g. :rvt)",
    )
