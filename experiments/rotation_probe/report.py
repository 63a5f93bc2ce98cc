"""The probe's table and learning curves from its result files (``results/probe_*.json``): the
section ``docs/RESULTS.md`` shows (:func:`benchmarks.results_sections.precision.rotation_probe_section`),
printed, with its plot written beside the results.

    .venv/bin/python -m experiments.rotation_probe.report
"""

from __future__ import annotations

from pathlib import Path

from benchmarks.results_sections.precision import rotation_probe_section

RESULTS = Path(__file__).resolve().parent / "results"


def main() -> None:
    print("\n".join(rotation_probe_section(RESULTS)))
    print(f"wrote {RESULTS / 'rotation_probe.png'}")


if __name__ == "__main__":
    main()
