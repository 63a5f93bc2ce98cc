"""A long fuzzing run of the policy server: the property of ``tests/serving/test_fuzz.py`` with
many more examples.

    .venv/bin/python -m benchmarks.fuzz_server [--examples 100000] [--seed 0] [--json FILE]

Frames from :func:`vihe.testing.requests.frames` (mutated requests, raw and corrupted bytes,
deep nesting) go through :meth:`PolicyServer.reply` with a small random policy; every reply must
hold :func:`vihe.testing.requests.check_reply` (a finite action with a unit quaternion inside the
workspace, or an error under 4 KB naming a field), and nothing but the project's errors may be
raised. Printed: examples, valid answers, field errors by field, and the time taken. A broken
invariant stops the run with Hypothesis' smallest failing frame.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from benchmarks.common import markdown_table, write_json
from vihe.serving.server import PolicyServer
from vihe.testing.requests import check_reply, frames, tiny_policy


def fuzz(examples: int, random_seed: int = 0) -> tuple[Counter, float]:
    """Run ``examples`` frames through a server; the outcome counts and the seconds taken."""
    server = PolicyServer(tiny_policy(), "tiny")
    workspace = server.config.workspace
    outcomes: Counter = Counter()

    @seed(random_seed)
    @settings(
        max_examples=examples,
        deadline=None,
        database=None,
        phases=[Phase.generate, Phase.shrink],
        suppress_health_check=list(HealthCheck),
    )
    @given(data=st.data())
    def property_holds(data) -> None:
        frame = data.draw(frames(workspace), label="frame")
        outcomes[check_reply(server.reply(frame), workspace)] += 1

    start = time.perf_counter()
    property_holds()
    return outcomes, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--examples", type=int, default=100_000, help="frames to try")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="also write the counts as JSON")
    args = parser.parse_args()
    outcomes, seconds = fuzz(args.examples, args.seed)
    total = sum(outcomes.values())
    errors = {k: v for k, v in outcomes.items() if k != "action"}
    print(f"examples: {total}, valid answers: {outcomes['action']}, field errors: {sum(errors.values())}")
    print(f"time: {seconds:.1f} s ({total / seconds:.0f} frames/s); every invariant held")
    rows = [{"field": k, "errors": v} for k, v in sorted(errors.items(), key=lambda kv: -kv[1])]
    print(markdown_table(rows, ["field", "errors"]))
    if args.json:
        write_json(
            args.json,
            {"examples": total, "valid_answers": outcomes["action"], "errors_by_field": errors, "seconds": seconds},
        )


if __name__ == "__main__":
    main()
