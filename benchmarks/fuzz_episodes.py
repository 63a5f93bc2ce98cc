"""Fuzzing the native episode reader: mutated ``episode.json`` files read through
:class:`vihe.data.native.NativeEpisode` must give a valid episode or an
:class:`~vihe.errors.EpisodeFormatError` naming the file (and, for a schema error, the key path),
never another exception.

    .venv/bin/python -m benchmarks.fuzz_episodes --examples 100000 [--seed 0] [--json OUT]

Prints how many examples ran, how many read as valid episodes and how many were refused, by the key
path (or reason) that refused them. ``tests/data/test_episode_fuzz.py`` runs the same mutations, a few
hundred of them, in CI. A mutation is one of: a value replaced by a random JSON value (NaN, huge
integers and path-like strings included), a key dropped, a key added, the text truncated, random
bytes.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections import Counter
from pathlib import Path

from hypothesis import HealthCheck, given, settings

from vihe.data.native import EPISODE_FILE
from vihe.testing.episodes import mutated_episode, verdict, write_tiny_episode


def fuzz(examples: int, folder: Path, seed: int | None = None) -> Counter:
    """Run ``examples`` mutations of a tiny episode written under ``folder``; the verdict counts."""
    episode = write_tiny_episode(folder / "episode0")
    base = json.loads((episode / EPISODE_FILE).read_text())
    counts: Counter = Counter()

    @settings(
        max_examples=examples,
        deadline=None,
        database=None,
        derandomize=seed is None,
        suppress_health_check=list(HealthCheck),
    )
    @given(data=mutated_episode(base))
    def run(data: bytes) -> None:
        (episode / EPISODE_FILE).write_bytes(data)
        counts[verdict(episode)] += 1

    if seed is not None:
        from hypothesis import seed as hypothesis_seed

        run = hypothesis_seed(seed)(run)
    run()
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--examples", type=int, default=10_000)
    parser.add_argument("--seed", type=int, help="a Hypothesis seed (default: derandomized, the same each run)")
    parser.add_argument("--json", help="also write the counts as JSON")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        counts = fuzz(args.examples, Path(tmp), args.seed)
    total = sum(counts.values())
    print(f"examples: {total}  valid: {counts['valid']}  refused: {total - counts['valid']}")
    for reason, n in counts.most_common():
        if reason != "valid":
            print(f"  {n:>7}  {reason}")
    if args.json:
        Path(args.json).write_text(json.dumps({"examples": total, "counts": dict(counts)}, indent=2))


if __name__ == "__main__":
    main()
