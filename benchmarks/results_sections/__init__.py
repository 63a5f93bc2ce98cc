"""The sections of ``docs/RESULTS.md``, by subject; ``benchmarks/results_doc.py`` puts them together.
Each section function reads its JSON from ``benchmarks/results`` and returns markdown lines
(nothing, or a "not run yet" line, where its results do not exist)."""
