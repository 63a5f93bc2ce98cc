"""Slow, obviously-correct references that the tests and benchmarks check the fast code against
(as ``numpy.testing`` ships with numpy): importable wherever ``vihe`` is installed."""
