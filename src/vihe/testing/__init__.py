"""Slow, obviously-correct references that the tests and benchmarks check the fast code against
(as ``numpy.testing`` ships with numpy): importable wherever ``vihe`` is installed."""

TINY_POLICY = [
    "rig.image_size=32",
    "network.patch_size=8",
    "network.dim=48",
    "network.depth=2",
    "network.heads=2",
    "network.head_dim=24",
    "network.stem_channels=8",
    "network.proprio_channels=8",
    "network.feature_channels=8",
    "network.head_hidden=32",
    "network.ff_mult=2",
    "network.dropout=0.0",
    "language.max_tokens=8",
    "data.max_points=4096",
]
"""Overrides of ``cpu-small`` for a small, randomly initialised policy that answers in a fraction of a second."""
