"""Command-line arguments several ``vihe`` commands share, defined once: one ``add_*`` per argument
(or group of arguments) declared alike in several subcommands. Where the commands word the help
differently, the helper takes it; the flag, its type and its default stay the helper's."""

from __future__ import annotations

import argparse
import math


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def positive_float(text: str) -> float:
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text}")
    return value


def port_number(text: str) -> int:
    """A TCP port, 0 (any free one) to 65535."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port from 0 to 65535, got {text}")
    return value


def check_bounds(flag: str, bounds) -> None:
    """``bounds`` (x0 y0 z0 x1 y1 z1, finite by their type) has each minimum below its maximum."""
    from vihe.errors import VIHEError

    if bounds is not None and not all(bounds[i] < bounds[i + 3] for i in range(3)):
        raise VIHEError(f"{flag} {' '.join(map(str, bounds))}: expected x0 < x1, y0 < y1, z0 < z1")


def check_output_file(flag: str, path: str | None) -> None:
    """``path`` can be written as a file: not a folder, and its nearest existing parent is a
    writable folder (missing folders are created on writing). Checked before any heavy work."""
    import os
    from pathlib import Path

    from vihe.errors import VIHEError

    if path is None:
        return
    file = Path(path)
    if file.is_dir():
        raise VIHEError(f"{flag} {path}: is a folder; expected a file path")
    parent = file.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise VIHEError(f"{flag} {path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK) or (file.exists() and not os.access(file, os.W_OK)):
        raise VIHEError(f"{flag} {path}: not writable")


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


def add_episode(parser, help: str) -> None:
    """The positional ``episode``: one episode folder."""
    parser.add_argument("episode", help=help)


def add_frame(parser, help: str | None = None, required: bool = True) -> None:
    """``--frame``: a frame index of the episode."""
    parser.add_argument("--frame", type=int, required=required, help=help)


def add_data(parser) -> None:
    """``--data``: the recorded episodes a command reads."""
    parser.add_argument("--data", nargs="+", required=True, help="episode, task or dataset folders")


def add_cache(parser, help: str = "preprocessing cache folder") -> None:
    parser.add_argument("--cache", help=help)


def add_cameras(parser, help: str) -> None:
    """``--cameras``: a subset of an episode's cameras, by name."""
    parser.add_argument("--cameras", nargs="+", help=help)


def add_image_size(parser, help: str | None = None) -> None:
    """``--image-size``: pixels per side of the rendered views (default 110, the paper's)."""
    parser.add_argument("--image-size", type=positive_int, default=110, help=help)


def add_keyframe_thresholds(
    parser,
    delta_help: str = "keyframes: joint velocity tolerance of a stop (default 0.1)",
    buffer_help: str = "keyframes: frames between two stops (default 4)",
) -> None:
    """``--stopping-delta``, ``--stopped-buffer``: PerAct's keyframe heuristic's thresholds
    (``vihe.data.keyframes``; the library's defaults)."""
    parser.add_argument("--stopping-delta", type=float, default=0.1, help=delta_help)
    parser.add_argument("--stopped-buffer", type=int, default=4, help=buffer_help)


def add_out(parser, help: str, default: str | None = None) -> None:
    """``--out``: where a command writes; required unless it has a default."""
    if default is None:
        parser.add_argument("--out", required=True, help=help)
    else:
        parser.add_argument("--out", default=default, help=f"{help} (default {default})")


def add_json_output(parser, what: str = "report") -> None:
    """``--json PATH``: also write what the command printed as JSON."""
    parser.add_argument("--json", help=f"also write the {what} as JSON")


def add_listen_address(parser, port: int, host_help: str, port_help: str) -> None:
    """``--host`` (the loopback unless told otherwise) and ``--port`` of a command that serves."""
    parser.add_argument("--host", default="127.0.0.1", help=host_help)
    parser.add_argument("--port", type=port_number, default=port, help=port_help)
