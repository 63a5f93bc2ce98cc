"""The documentation's commands against the real command line: every ``vihe ...`` in README.md and
docs/*.md (docs/RESULTS.md is generated and skipped) names an existing subcommand and only existing
flags, concrete ones parse, every ``python -m``/``torchrun -m`` module and ``scripts/`` script named
exists, every relative link resolves, and the cheap commands run for real."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib.util
import io
import itertools
import json
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest

from vihe.cli import build_parser, main

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted(p for p in (REPO / "docs").glob("*.md") if p.name != "RESULTS.md")]

FENCE = re.compile(r"^```(\S*)\s*\n(.*?)^```", re.DOTALL | re.MULTILINE)
SHELL_BLOCKS = {"", "bash", "sh", "shell", "console"}
INLINE = re.compile(r"`([^`\n]+)`")
# A placeholder the reader fills in (EPISODE, RUN_DIR, N, HOST:PORT, ...), or an elision.
PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*(:[A-Z0-9_]+)?$|\.\.\.")
MODULE = re.compile(r"(?:\bpython3?|\btorchrun)\b[^`\n]*?\s-m\s+([A-Za-z_][\w.]*\w)(?![\w.<])")
SCRIPT = re.compile(r"\b(?:bash|python3?|sh)\s+((?:\./)?scripts/[\w./-]+)")
LINK = re.compile(r"\]\(([^)\s]+)\)")
# Settings the docs show as mistakes, with the error they are documented to give.
DOCUMENTED_MISTAKES = {("network.dpeth", "4"): "did you mean 'depth'?"}
SETTING = re.compile(r"^([a-z_][a-z0-9_]*(?:\.[a-z_][a-z0-9_]*)*)=(.+)$")


@dataclass(frozen=True)
class Command:
    """One ``vihe`` command line of a doc: where it is, its arguments after ``vihe``, and whether
    it came from a shell block (complete, to be parsed) or an inline code span (a fragment)."""

    where: str
    args: tuple[str, ...]
    complete: bool

    def __str__(self) -> str:
        return f"{self.where}: vihe {' '.join(self.args)}"


def _shell_lines(text: str) -> list[tuple[int, str]]:
    """The logical lines of the doc's shell code blocks (continuations joined), with line numbers."""
    lines = []
    for block in FENCE.finditer(text):
        if block.group(1) not in SHELL_BLOCKS:
            continue
        first = text.count("\n", 0, block.start(2)) + 1
        pending, start = "", first
        for offset, line in enumerate(block.group(2).splitlines()):
            if not pending:
                start = first + offset
            if line.rstrip().endswith("\\"):
                pending += line.rstrip()[:-1] + " "
                continue
            lines.append((start, pending + line))
            pending = ""
    return lines


def _vihe_args(segment: str) -> tuple[str, ...] | None:
    """The arguments of a ``vihe`` invocation in one shell segment, or None if it invokes no vihe.

    Accepts ``vihe``, ``.venv/bin/vihe``, environment assignments before it, and ``python -m
    vihe.cli`` / ``torchrun ... -m vihe.cli``."""
    try:
        tokens = shlex.split(segment, comments=True)
    except ValueError:
        return None
    if tokens and tokens[-1] == "&":  # run in the background
        tokens = tokens[:-1]
    while tokens and re.match(r"^[A-Za-z_]\w*=", tokens[0]):
        tokens = tokens[1:]
    if not tokens:
        return None
    if tokens[0] == "vihe" or tokens[0].endswith("/bin/vihe"):
        return tuple(tokens[1:])
    runner = Path(tokens[0]).name in ("python", "python3", "torchrun")
    if runner and "-m" in tokens[:-1] and tokens[tokens.index("-m") + 1] == "vihe.cli":
        return tuple(tokens[tokens.index("-m") + 2 :])
    return None


def _segments(line: str) -> list[str]:
    """A shell line split at ``&&``, ``||``, ``;`` and pipes."""
    return [s.strip() for s in re.split(r"\s(?:&&|\|\||;|\|)\s|;\s*$", line) if s.strip()]


def doc_commands(path: Path, root: Path = REPO) -> list[Command]:
    """Every ``vihe`` command of one doc: its shell blocks' lines and its inline code spans."""
    text = path.read_text()
    name = path.relative_to(root)
    commands = []
    for number, line in _shell_lines(text):
        for segment in _segments(line):
            args = _vihe_args(segment)
            if args is not None:
                commands.append(Command(f"{name}:{number}", args, complete=True))
    outside = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)  # keep line numbers
    for span in INLINE.finditer(outside):
        if span.group(1).startswith("vihe "):
            args = _vihe_args(span.group(1))
            if args is not None:
                number = outside.count("\n", 0, span.start()) + 1
                commands.append(Command(f"{name}:{number}", args, complete=False))
    return commands


ALL_COMMANDS = [c for doc in DOCS for c in doc_commands(doc)]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {option for action in parser._actions for option in action.option_strings}


def subcommand_path(
    parser: argparse.ArgumentParser, args: list[str]
) -> tuple[list[str], argparse.ArgumentParser, list[str]]:
    """Walk ``args`` down the subcommands: (the subcommand names, the parser they end at, the
    remaining arguments). Raises LookupError naming an unknown subcommand."""
    path, current, rest = [], parser, list(args)
    while (choices := _subparsers(current)) and rest:
        positional = next((a for a in rest if not a.startswith("-")), None)
        if positional is None:
            break
        if positional not in choices:
            raise LookupError(
                f"unknown subcommand {' '.join(['vihe', *path, positional])!r} (known: {sorted(choices)})"
            )
        rest.remove(positional)
        path.append(positional)
        current = choices[positional]
    return path, current, rest


def check_command(parser: argparse.ArgumentParser, command: Command) -> list[str]:
    """What is wrong with ``command`` against ``parser``: an unknown subcommand or flag, or (for a
    complete command without placeholders) what argparse refuses. Empty when it is right."""
    args = [a.strip("[]") if a.startswith("[") else a for a in command.args]
    try:
        path, current, rest = subcommand_path(parser, args)
    except LookupError as exc:
        return [f"{command}: {exc}"]
    if _subparsers(current):
        if not command.complete and not rest:
            return []  # an inline mention of a command group, e.g. `vihe sim`
        return [f"{command}: {' '.join(['vihe', *path])!r} needs a subcommand ({sorted(_subparsers(current))})"]
    known = _options(current)
    problems = []
    for arg in rest:
        flag = arg.split("=", 1)[0]
        if (flag.startswith("--") or re.match(r"^-[A-Za-z]", flag)) and flag not in known:
            problems.append(f"{command}: 'vihe {' '.join(path)}' has no flag {flag} (flags: {sorted(known)})")
    placeholders = [a for a in args if PLACEHOLDER.search(a.split("=", 1)[-1])]
    if command.complete and not problems and not placeholders:
        refusal = io.StringIO()
        try:
            with contextlib.redirect_stderr(refusal):
                parser.parse_args(args)
        except SystemExit:
            message = refusal.getvalue().strip().splitlines()[-1:] or ["?"]
            problems.append(f"{command}: argparse refuses it: {message[0]}")
    return problems


def doc_settings(path: Path, root: Path = REPO) -> list[tuple[str, str, str, tuple[str, ...]]]:
    """Every config setting ``key=value`` a doc names: each ``--set`` argument of its commands, and
    each inline code span of settings with a dotted key (``rig.zoom=1``) or a top-level policy key
    (``inference_stages=1``), or a ``--set key=value`` span. As (where, key, value, alongside):
    ``alongside`` the other settings of the same command or span, which it is checked with (a
    setting may need another, ``network.rotation_reader=window network.in_hand_rotation_from_renders=true``)."""
    from vihe.policies.vihe.configuration import VIHEConfig

    top_level = {f.name for f in dataclasses.fields(VIHEConfig)}
    found = []
    for command in doc_commands(path, root):
        group = tuple(a for flag, a in itertools.pairwise(command.args) if flag == "--set")
        found += [(str(command), a, group) for a in group]
    text = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), path.read_text())
    for span in INLINE.finditer(text):
        try:
            tokens = shlex.split(span.group(1))
        except ValueError:
            continue
        where = f"{path.relative_to(root)}:{text.count(chr(10), 0, span.start()) + 1}"
        if tokens[:1] == ["--set"]:
            group = tuple(a for flag, a in itertools.pairwise(tokens) if flag == "--set")
            found += [(where, a, group) for a in group]
        elif len(tokens) == 1 or tokens and all(SETTING.match(t) and "." in t.partition("=")[0] for t in tokens):
            found += [(where, t, tuple(tokens)) for t in tokens]
    settings = []
    for where, setting, group in found:
        match = SETTING.match(setting)
        if match and ("." in match.group(1) or match.group(1) in top_level):
            alongside = tuple(
                g for g in group if g != setting and SETTING.match(g) and not _is_placeholder(SETTING.match(g).group(2))
            )
            settings.append((where, match.group(1), match.group(2), alongside))
    return settings


def _is_placeholder(value: str) -> bool:
    return "|" in value or bool(PLACEHOLDER.search(value))


@functools.cache
def _preset(name: str):
    from vihe.training.config import load_train_config

    return load_train_config(name)


def check_setting(key: str, value: str, alongside: tuple[str, ...] = ()) -> str | None:
    """Why ``--set key=value`` (after the settings ``alongside`` it) is refused by every preset (None
    when one accepts it). A placeholder or a list of alternatives (``S``, ``on|off``) is checked as
    the key alone, with its default."""
    from vihe.config import to_dict
    from vihe.errors import ConfigError
    from vihe.training.config import PRESETS

    refusals = []
    for preset in PRESETS:
        config = _preset(preset)
        text = value
        if _is_placeholder(value):
            node = {"training": to_dict(config.training), **to_dict(config.policy)}
            for part in key.split("."):
                node = node.get(part, "?") if isinstance(node, dict) else "?"
            text = json.dumps(node)
        try:
            config.override([*alongside, f"{key}={text}"])
            return None
        except ConfigError as exc:
            refusals.append(f"{preset}: {exc}")
    return "; ".join(refusals)


def _module_exists(name: str) -> bool:
    """``python -m name`` would find something to run: a repo module or package with a __main__
    (benchmarks.*, experiments.*, vihe.*), or an installed module."""
    for root in (REPO, REPO / "src"):
        base = root.joinpath(*name.split("."))
        if base.with_suffix(".py").is_file() or (base / "__main__.py").is_file():
            return True
    if name.split(".")[0] in ("vihe", "benchmarks", "experiments"):
        return False
    return importlib.util.find_spec(name) is not None


def test_the_docs_name_vihe_commands():
    # The extraction itself: if it found nothing, every other check would pass vacuously.
    wheres = {c.where.split(":")[0] for c in ALL_COMMANDS}
    assert {"README.md", "docs/training.md", "docs/simulation.md", "docs/serving.md"} <= wheres, wheres
    assert any(c.args[:2] == ("sim", "eval") for c in ALL_COMMANDS)


def test_every_documented_command_names_real_subcommands_and_flags():
    parser = build_parser()
    problems = [p for c in ALL_COMMANDS for p in check_command(parser, c)]
    assert not problems, "\n".join(problems)


def test_the_checker_refuses_a_misspelt_flag_an_unknown_subcommand_and_a_bad_value():
    parser = build_parser()
    good = Command("x", ("sim", "eval", "--policy", "oracle", "--tasks", "PickCube-v1", "--episodes", "2"), True)
    assert check_command(parser, good) == []
    assert "no flag --episdoes" in check_command(parser, Command("x", ("sim", "eval", "--episdoes", "2"), False))[0]
    assert "unknown subcommand 'vihe sim evaluate'" in check_command(parser, Command("x", ("sim", "evaluate"), True))[0]
    refused = check_command(parser, Command("x", ("render", "ep", "--frame", "0", "--stage", "5", "--out", "a"), True))
    assert refused and "argparse refuses it" in refused[0]
    # Placeholders are not parsed, but their flags are still checked.
    assert check_command(parser, Command("x", ("train", "--data", "DIR", "--steps", "N", "--out", "RUN"), True)) == []


def test_extraction_joins_continuations_splits_chains_and_drops_comments(tmp_path):
    doc = tmp_path / "doc.md"
    doc.write_text(
        "intro `vihe view EPISODE --html out.html` and `vihe/1`\n"
        "```bash\n"
        "bash scripts/setup.sh && .venv/bin/vihe quickstart   # the main job\n"
        "E=x vihe train --data a \\\n    --steps 3 --out r\n"
        "torchrun --nproc_per_node=2 -m vihe.cli train --data a --steps 1 --out r &\n"
        "```\n"
        "```python\nvihe = 1\n```\n"
    )
    found = [(c.args, c.complete) for c in doc_commands(doc, root=tmp_path)]
    assert found == [
        (("quickstart",), True),
        (("train", "--data", "a", "--steps", "3", "--out", "r"), True),
        (("train", "--data", "a", "--steps", "1", "--out", "r"), True),
        (("view", "EPISODE", "--html", "out.html"), False),
    ]


def test_every_documented_config_setting_exists_and_takes_its_value():
    settings = [s for doc in DOCS for s in doc_settings(doc)]
    assert len({k for _, k, _, _ in settings}) >= 30, "the ablation table and the --set examples were not found"
    problems = []
    for where, key, value, alongside in settings:
        why = check_setting(key, value, alongside)
        if (key, value) in DOCUMENTED_MISTAKES:
            expected = DOCUMENTED_MISTAKES[key, value]
            if why is None or expected not in why:
                problems.append(f"{where}: {key}={value}: documented as refused with {expected!r}, got {why}")
        elif why:
            problems.append(f"{where}: {key}={value}: {why}")
    assert not problems, "\n".join(problems)


def test_the_setting_check_refuses_a_misspelt_key_and_a_bad_value():
    assert check_setting("rig.zoom", "1") is None and check_setting("network.learned_positions", "on|off") is None
    # a setting that needs another is checked with the settings beside it in its command or span
    assert "rotation_reader=window" in check_setting("network.in_hand_rotation_from_renders", "true")
    assert check_setting("network.in_hand_rotation_from_renders", "true", ("network.rotation_reader=window",)) is None
    assert "did you mean" in check_setting("network.dpeth", "4")
    assert check_setting("rig.in_hand_placement", "sideways") is not None


def test_every_module_and_script_the_docs_run_exists():
    missing = []
    for doc in DOCS:
        text = doc.read_text()
        for match in MODULE.finditer(text):
            if not _module_exists(match.group(1)):
                line = text.count("\n", 0, match.start()) + 1
                missing.append(f"{doc.relative_to(REPO)}:{line}: python -m {match.group(1)}: no such module")
        for match in SCRIPT.finditer(text):
            if not (REPO / match.group(1)).is_file():
                line = text.count("\n", 0, match.start()) + 1
                missing.append(f"{doc.relative_to(REPO)}:{line}: {match.group(1)}: no such script")
    assert not missing, "\n".join(missing)


def test_every_relative_link_resolves():
    broken = []
    for doc in DOCS:
        text = doc.read_text()
        for match in LINK.finditer(text):
            target = match.group(1).split("#", 1)[0]
            if not target or re.match(r"^[a-z]+:", target):
                continue  # an anchor in the same page, or a URL
            if not (doc.parent / target).exists():
                line = text.count("\n", 0, match.start()) + 1
                broken.append(f"{doc.relative_to(REPO)}:{line}: {match.group(1)}")
    assert not broken, "\n".join(broken)


def test_vihe_help_and_every_documented_subcommands_help_run(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    listed = capsys.readouterr().out
    parser = build_parser()
    paths = set()
    for command in ALL_COMMANDS:
        try:
            paths.add(tuple(subcommand_path(parser, list(command.args))[0]))
        except LookupError:
            pass  # reported by the flag test
    assert paths
    for path in sorted(paths):
        assert not path or path[0] in listed, path
        with pytest.raises(SystemExit) as done:
            main([*path, "--help"])
        assert done.value.code == 0, path
        assert "usage: " + " ".join(["vihe", *path]) in capsys.readouterr().out, path


def test_the_documented_inspect_commands_run_on_the_sample_episodes(episode_dir, capsys):
    """Each doc's ``vihe inspect`` of the RLBench sample data, run as written (the docs' relative
    ``../shared/data/rlbench`` is wherever the sample data lives: the ``episode_dir`` fixture's root)."""
    root = episode_dir.parents[3]  # <root>/open_drawer/all_variations/episodes/episode0
    runs = [
        c for c in ALL_COMMANDS if c.complete and c.args[:1] == ("inspect",) and "shared/data/rlbench/" in c.args[1]
    ]
    assert any(Path(c.args[1]).name == episode_dir.name for c in runs), "the docs show no inspect of a sample episode"
    for command in runs:
        target = root / command.args[1].partition("shared/data/rlbench/")[2]
        assert main(["inspect", str(target), *command.args[2:]]) == 0, command
        out = capsys.readouterr().out
        if "--json" in command.args:
            info = json.loads(out)
            for episode in info if isinstance(info, list) else [info]:
                assert episode["frames"] > 0 and episode["keyframes"] and episode["instructions"], command
        else:
            assert "open the" in out, command  # the table's instruction column


def test_the_readme_shows_the_setup_and_test_commands_ci_runs():
    lines = [line.split("#", 1)[0].strip() for _, line in _shell_lines((REPO / "README.md").read_text())]
    assert "bash scripts/setup.sh && .venv/bin/vihe quickstart" in lines
    assert "bash scripts/test.sh" in lines
    ci = [line.strip() for line in (REPO / ".ci" / "run").read_text().splitlines()]
    assert "bash scripts/test.sh" in ci, "CI must run the README's test command"
