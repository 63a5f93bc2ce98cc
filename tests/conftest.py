"""Shared fixtures: the real RLBench episodes in ../shared (or $VIHE_RLBENCH_DATA)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def rlbench_root() -> Path:
    return Path(os.environ.get("VIHE_RLBENCH_DATA", REPO.parent / "shared" / "data" / "rlbench")).resolve()


@pytest.fixture(scope="session")
def rlbench_data() -> Path:
    root = rlbench_root()
    if not (root / "open_drawer").is_dir():
        pytest.skip(f"RLBench sample data not found at {root} (set VIHE_RLBENCH_DATA)")
    return root


@pytest.fixture(scope="session")
def episode_dir(rlbench_data: Path) -> Path:
    return rlbench_data / "open_drawer" / "all_variations" / "episodes" / "episode0"
