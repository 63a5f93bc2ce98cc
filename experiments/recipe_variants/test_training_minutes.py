"""``experiments/recipe_variants/training_minutes.py``: a paused sitting counts its training, not its pause."""

from __future__ import annotations

import pytest

from experiments.recipe_variants.training_minutes import sitting_minutes


def test_a_pause_counts_as_one_typical_interval():
    times = [6.0 * i for i in range(101)]  # 100 intervals of 6 s: 10 min
    active, paused = sitting_minutes(times, gap=10.0)
    assert active == pytest.approx(10.0) and paused == 0.0
    stopped = times[:51] + [t + 1800.0 for t in times[51:]]  # a 30-min SIGSTOP after the 50th interval
    active, paused = sitting_minutes(stopped, gap=10.0)
    assert active == pytest.approx(10.0)
    assert paused == pytest.approx(30.0)
    assert sitting_minutes([3.0], gap=10.0) == (0.0, 0.0)
