"""Shared pieces of the policy benchmarks: real (or synthetic) scenes and batches, timing, tables."""

from __future__ import annotations

import itertools
import os
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
EPISODES = (
    Path(os.environ.get("VIHE_RLBENCH_DATA", REPO.parent / "shared" / "data" / "rlbench"))
    / "open_drawer"
    / "all_variations"
    / "episodes"
)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def scene_batch(config, batch_size: int, device, seed: int = 0) -> tuple[dict, str]:
    """A training batch from the real episodes' cache (or the synthetic tabletop without them).

    Language tokens are random tensors of the right shape: the encoder runs once per instruction
    and is not part of a step.
    """
    from vihe.policies.vihe.processor_vihe import proprioception

    g = torch.Generator().manual_seed(seed)
    if (EPISODES / "episode0").is_dir():
        from vihe.data.samples import SampleDataset, cache_episodes

        d = config.data
        eps = cache_episodes(
            [EPISODES / "episode0"],
            cameras=d.cameras,
            bounds=config.workspace,
            frame_stride=d.frame_stride,
            stopping_delta=d.stopping_delta,
            stopped_buffer=d.stopped_buffer,
            progress=False,
            outliers=(d.outlier_voxel, d.outlier_min_points),
            depth_median=d.depth_median,
        )
        ds = SampleDataset(eps, d.max_points, d.max_keyframe_steps)
        batch = ds.batch(torch.arange(batch_size) % len(ds), g)
        source = f"{EPISODES / 'episode0'} ({len(ds)} samples, {batch['points'].shape[1]} points each)"
    else:
        from vihe.data.synthetic import tabletop_scene

        pts, cols, pose = [], [], []
        for b in range(batch_size):
            p, c, q = tabletop_scene(seed=b, n_points=config.data.max_points or 40000)
            pts.append(torch.from_numpy(p))
            cols.append(torch.from_numpy(c))
            pose.append(torch.tensor(q, dtype=torch.float32))
        batch = {
            "points": torch.stack(pts),
            "colors": torch.stack(cols),
            "valid": torch.ones(batch_size, len(pts[0]), dtype=torch.bool),
            "pose": torch.stack(pose),
            "open": torch.zeros(batch_size, dtype=torch.long),
            "collision": torch.ones(batch_size, dtype=torch.long),
            "proprio": proprioception(torch.ones(batch_size), torch.zeros(batch_size, 2), torch.zeros(batch_size), 25),
            "gripper_pose": torch.tensor([[0.0, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0]]).expand(batch_size, 7).clone(),
        }
        source = "synthetic tabletop"
        print("no RLBench episodes found: using the synthetic tabletop scene", file=sys.stderr)
    batch["language"] = torch.randn(batch_size, config.language.max_tokens, config.language.embedding_dim, generator=g)
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}, source


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        lines.append("| " + " | ".join(f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c]) for c in columns) + " |")
    return "\n".join(lines)


def write_json(path: str | Path, result: dict) -> None:
    """Write a result atomically, with what recorded it (:func:`recorded`) as its ``recorded`` key."""
    from vihe.io import write_json as write

    write(path, {"recorded": recorded(), **{k: v for k, v in result.items() if k != "recorded"}})
    print(f"wrote {path}")


def _git(*argv: str) -> str:
    import subprocess

    try:
        return subprocess.run(["git", *argv], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def _commit() -> str:
    """The checkout's commit, ``+dirty`` with uncommitted changes to tracked files."""
    commit = _git("rev-parse", "--short", "HEAD") or "unknown"
    return commit + "+dirty" if _git("status", "--porcelain", "--untracked-files=no") else commit


def _now() -> str:
    import datetime

    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


# What the process started from: a run that outlives a commit (hours of training) still ran the code
# it started with, so its result names that commit, not the one checked out when it writes.
_START = {"commit": _commit(), "date": _now()}


def recorded(start: dict | None = None) -> dict:
    """Commit (``+dirty`` with uncommitted changes) the run started from, machine, and the dates it
    started and wrote, so file names can say what a result is and the file itself says where and
    when; ``commit_at_write`` where the checkout moved on while it ran. The run is this process
    unless ``start`` (``{"commit", "date"}``, :func:`starting_now`) says when another began."""
    import platform

    start = start or _START
    out = {
        "commit": start["commit"],
        "machine": f"{cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}",
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "started": start["date"],
        "date": _now(),
    }
    now = _commit()
    if now != start["commit"]:
        out["commit_at_write"] = now
    return out


def starting_now() -> dict:
    """The checkout's commit and the date, as a run starting now starts from (:func:`recorded`)."""
    return {"commit": _commit(), "date": _now()}


def cpu_model() -> str:
    """The CPU's model name (Linux ``/proc/cpuinfo``; the platform's processor string elsewhere)."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def result_dirs() -> list[Path]:
    """Where results live: the maintained benchmarks' folder, then each study's under ``experiments/``."""
    return [RESULTS, *sorted(p for p in (REPO / "experiments").glob("*/results") if p.is_dir())]


def result_path(name: str) -> Path:
    """The result file called ``name`` (a bare file name, unique across :func:`result_dirs`), or
    where the maintained benchmarks would write it when no folder has it."""
    return next((d / name for d in result_dirs() if (d / name).is_file()), RESULTS / name)


def result_paths(pattern: str) -> list[Path]:
    """Every result file matching ``pattern`` in any results folder, ordered by file name."""
    return sorted((p for d in result_dirs() for p in d.glob(pattern)), key=lambda p: p.name)


def add_common_arguments(parser, configs: list[str], name: str) -> None:
    """--configs, --threads, --devices, --json shared by the policy benchmarks."""
    parser.add_argument("--configs", nargs="+", default=configs)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--devices", nargs="+", default=None)
    parser.add_argument("--json", default=str(RESULTS / f"{name}.json"))


def setup_devices(args) -> list[str]:
    """Apply --threads; the devices to measure (cpu, and cuda when present, unless --devices)."""
    if args.threads:
        torch.set_num_threads(args.threads)
    return args.devices or (["cpu"] + (["cuda"] if torch.cuda.is_available() else []))


def median_ms(times: list[float]) -> float:
    return float(np.median(times)) * 1e3


class Stopwatch:
    """A stage-loop hook (``VIHEPolicy.run_stages(on_lap=...)``): adds the wall time since the
    previous lap to ``timings[part]``, synchronising a CUDA device first."""

    def __init__(self, timings: dict, device) -> None:
        self.timings, self.device = timings, torch.device(device)
        self.last = self._now()

    def _now(self) -> float:
        import time

        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def __call__(self, part: str) -> None:
        now = self._now()
        self.timings[part] = self.timings.get(part, 0.0) + now - self.last
        self.last = now


def run_rows(commands: dict, results: Path, log_dir: Path, jobs: int) -> None:
    """Run ``learning_protocol.py`` rows ``jobs`` at a time, sharing the cores (``commands``: row
    name -> ``threads -> argv``); a row already in ``results``' variants is skipped, so a sweep
    resumes. Each row logs to ``log_dir/<name>.log``."""
    import json
    import subprocess
    import time

    done = set(json.loads(results.read_text())["variants"]) if results.is_file() else set()
    todo = [n for n in commands if n not in done]
    running: list[tuple[str, subprocess.Popen, object]] = []
    log_dir.mkdir(parents=True, exist_ok=True)
    threads = max(1, (os.cpu_count() or 1) // jobs)
    while todo or running:
        while todo and len(running) < jobs:
            name = todo.pop(0)
            log = open(log_dir / f"{name}.log", "w")  # noqa: SIM115 (closed when the row ends)
            print(f"start {name}", flush=True)
            running.append((name, subprocess.Popen(commands[name](threads), stdout=log, stderr=log, cwd=REPO), log))
        time.sleep(5)
        for item in list(running):
            name, proc, log = item
            if proc.poll() is not None:
                log.close()
                running.remove(item)
                print(f"{name}: exit {proc.returncode} (log {log_dir / (name + '.log')})", flush=True)


def sweep_main(doc: str, grid: dict, command, results: Path, log_dir: Path, table) -> None:
    """The command line of a row sweep (``lr_sweep.py``, ``refinement_rows.py``): ``--jobs``,
    ``--only NAME ...``, ``--table``; runs the missing rows (:func:`run_rows`), prints ``table()``."""
    import argparse

    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--jobs", type=int, default=2, help="rows trained at once (sharing the cores)")
    parser.add_argument("--only", nargs="+", choices=sorted(grid), help="these rows only")
    parser.add_argument("--table", action="store_true", help="print the results table and stop")
    args = parser.parse_args()
    if not args.table:
        names = args.only or list(grid)
        run_rows({n: (lambda threads, n=n: command(n, threads)) for n in names}, results, log_dir, args.jobs)
    print(table())


def protocol_command(name: str, steps: int, results: Path, out: Path, threads: int, sets: list[str], *extra) -> list:
    """The ``learning_protocol.py`` command of one ad-hoc sweep row (its ``--set`` switches and any
    ``extra`` arguments)."""
    return [
        sys.executable,
        "-m",
        "benchmarks.learning_protocol",
        "--ad-hoc",
        "--variant",
        name,
        "--steps",
        str(steps),
        "--json",
        str(results),
        "--out",
        str(out),
        "--threads",
        str(threads),
        *extra,
        *[x for s in sets for x in ("--set", s)],
    ]


def named_sources(items: list[str]) -> dict[str, str]:
    """``{name: source}`` from command-line items ``SOURCE`` or ``NAME=SOURCE`` (a bare source
    names itself)."""
    return dict(item.partition("=")[::2] if "=" in item else (item, item) for item in items)


def require_folders(folders: list[str], option: str = "--data", distinct_names: bool = False) -> None:
    """Stop (exit code 2, as for any bad input), naming it, at the first of ``folders`` (given by
    ``option``) that is not a folder; with ``distinct_names``, also where two share a name (a report
    keyed by folder name would keep only the last)."""
    import sys

    for folder in folders:
        if not Path(folder).is_dir():
            print(f"{option} {folder}: no such folder", file=sys.stderr)
            raise SystemExit(2)
    names = [Path(folder).name for folder in folders]
    if distinct_names and len(set(names)) != len(names):
        print(
            f"{option}: the folders must have different names (the report is keyed by them): {names}", file=sys.stderr
        )
        raise SystemExit(2)


def add_study_policy_arguments(parser, shipped: dict) -> None:
    """A study's ``--policies`` (which to run, default the shipped ones), ``--policy NAME=SOURCE``
    (another: a run or checkpoint folder) and ``--set KEY=VALUE`` (acting settings of those)."""
    parser.add_argument("--policies", default=",".join(shipped))
    parser.add_argument("--policy", action="append", default=[], metavar="NAME=SOURCE", help="another policy")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="acting change for every run")


def study_policies(args, shipped: dict) -> tuple[dict, list[str]]:
    """``({name: source}, names to run)`` from :func:`add_study_policy_arguments`'s options; a bad
    one stops before anything runs. A name is letters, digits, ``-`` and ``_`` (it names result
    files); the shipped names keep their sources (another would pose as their reports), and
    ``--set`` only goes with added policies (the shipped ones act as shipped)."""
    known = dict(shipped)
    for item in args.policy:
        name, _, source = item.partition("=")
        if not (name and source) or not all(c.isalnum() or c in "-_" for c in name):
            raise SystemExit(f"--policy {item!r}: expected NAME=SOURCE, NAME of letters, digits, - and _")
        if name in shipped:
            raise SystemExit(f"--policy {name}: the study's own name for {shipped[name]}; pick another")
        known[name] = source
    names = args.policies.split(",")
    if unknown := sorted(set(names) - set(known)):
        raise SystemExit(f"--policies: unknown {', '.join(unknown)} (known: {', '.join(known)}; add one with --policy)")
    if args.set and (fixed := sorted(set(names) & set(shipped))):
        raise SystemExit(f"--set: only for policies added with --policy, not {', '.join(fixed)}")
    return known, names


def evaluation_mismatch(cmd: list[str], report: dict) -> str | None:
    """How the ``vihe sim eval`` command ``cmd`` differs from the one that wrote ``report`` (its
    policy, seed or ``--set`` overrides), or None where they agree. The policy is compared by its
    weights where they can be told (:func:`same_policy`)."""

    def values(flag: str) -> list[str]:
        return [value for key, value in itertools.pairwise(cmd) if key == flag]

    source = values("--policy")[0]
    if not same_policy(report.get("policy"), report.get("policy_sha256"), source):
        return f"policy {report.get('policy')!r} there, {source!r} asked"
    wanted = {"seed": values("--seed")[:1], "overrides": values("--set")}
    found = {"seed": [str(report.get("seed"))], "overrides": list(report.get("overrides", []))}
    for key, value in wanted.items():
        if found[key] != value:
            return f"{key} {found[key]} there, {value} asked"
    return None


def same_policy(recorded: object, recorded_sha256: object, source: str) -> bool:
    """Whether a report written for policy ``recorded`` (its weights' digest ``recorded_sha256``,
    where the report has one) is of the policy ``source`` names. By digest where both can be had;
    a report without one matches the same name, or another name whose checkpoint has the same
    weights and config."""
    from vihe.checkpoint import policy_digest
    from vihe.errors import VIHEError

    def digest(name: object) -> str | None:
        try:
            return policy_digest(str(name)) if name is not None else None
        except (VIHEError, OSError):  # not here (an ignored run folder), oracle, a server
            return None

    wanted = digest(source)
    if recorded_sha256 and wanted:
        return recorded_sha256 == wanted
    if recorded == source:
        return True
    return wanted is not None and digest(recorded) == wanted


def run_missing_evaluations(runs: list[tuple[list[str], Path]]) -> None:
    """Run each ``(command, result file)`` whose file is not there yet (a stopped study goes on
    where it stopped), one after the other, and add to each report the ``recorded`` of the code it
    started from (each command is a process of its own, which reads the tree as it is then). A file
    that another evaluation wrote (another policy source, seed or acting settings under the same
    name) stops the study before anything runs (exit code 2): its numbers would pass for these."""
    import json
    import subprocess

    from vihe.io import write_json as write

    for cmd, out in runs:
        if out.exists() and (why := evaluation_mismatch(cmd, json.loads(out.read_text()))):
            print(
                f"{out}: written by another evaluation ({why}); remove it or name the policy otherwise", file=sys.stderr
            )
            raise SystemExit(2)
    for cmd, out in runs:
        if out.exists():
            print(f"{out.name}: there, skipped", flush=True)
            continue
        at_start = recorded(starting_now())  # the child's start, not this study's
        print("$", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
        write(out, {"recorded": at_start, **json.loads(out.read_text())})
