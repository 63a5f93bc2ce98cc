"""``rig_turn_probe.py``'s readout: held-out ridge regression of the rig's turn from the head's inputs."""

from __future__ import annotations

import numpy as np

from experiments.rotation_refinement.rig_turn_probe import linear_readout


def _samples(signal: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    offsets = np.repeat(np.linspace(-30, 30, 7), 60)  # offset-major, as the probe collects them
    groups = np.tile(np.arange(60), 7)
    scene = rng.normal(size=(60, 40))[groups]  # what each sample's scene contributes, whatever its turn
    X = scene + rng.normal(size=(len(offsets), 40)) * 0.5
    X[:, :3] += signal * offsets[:, None] / 30
    return X, offsets, groups


def test_a_turn_the_inputs_carry_is_read_on_held_out_samples():
    X, y, groups = _samples(signal=4.0)
    r = linear_readout(X, y, groups)
    assert r["held_out"] == 20 * 7  # a third of the samples, every offset of each
    assert r["correlation"] > 0.9 and r["mae"] < 0.3 * r["mae_constant"]


def test_inputs_without_the_turn_read_nothing():
    X, y, groups = _samples(signal=0.0)
    r = linear_readout(X, y, groups)
    assert abs(r["correlation"]) < 0.3 and r["mae"] > 0.9 * r["mae_constant"]
