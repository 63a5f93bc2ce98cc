"""``benchmarks/train_throughput.py --variants ... --rounds N``: the per-variant summary."""

from __future__ import annotations

from benchmarks.train_throughput import median_rounds


def test_each_variant_keeps_its_median_round_and_lists_them_all():
    def row(variant, ms, round_):
        return {
            "device": "cpu",
            "config": "cpu-small",
            "precision": "bf16",
            "variant": variant,
            "ms_per_step": ms,
            "round": round_,
        }

    rounds = [row("", 400.0, 0), row("network.conv_kernel=1", 250.0, 0), row("", 380.0, 1)]
    rounds += [row("network.conv_kernel=1", 300.0, 1), row("", 420.0, 2), row("network.conv_kernel=1", 260.0, 2)]
    rows = {r["variant"]: r for r in median_rounds(rounds)}
    assert rows[""]["ms_per_step"] == 400.0 and rows[""]["rounds_ms"] == [400.0, 380.0, 420.0]
    assert rows["network.conv_kernel=1"]["ms_per_step"] == 260.0
    assert all("round" not in r for r in rows.values())
