"""Shared fixtures: the real RLBench episodes in ../shared (or $VIHE_RLBENCH_DATA); the
``needs_sim`` marker of tests that run the simulator."""

from __future__ import annotations

import functools
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vihe.testing import TINY_POLICY

REPO = Path(__file__).resolve().parents[1]

# Importing ManiSkill (an install can be broken: numpy 2 under mplib) and creating a renderer
# (ensure_vulkan may find no driver, or one that does not load) are the one test that the
# simulator runs; in a child process, so that a driver's crash or log stays out of this one.
_SIM_PROBE = (
    "from vihe.sim.maniskill import _import_maniskill; _import_maniskill(); import sapien; sapien.render.RenderSystem()"
)


@functools.cache
def simulator_missing() -> str | None:
    """Why the simulator cannot run here (ManiSkill not importable, no working Vulkan), None if it can."""
    if importlib.util.find_spec("mani_skill") is None:
        return "needs the sim extra (pip install 'vihe[sim]')"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    probe = subprocess.run(
        [sys.executable, "-c", _SIM_PROBE], env=env, capture_output=True, text=True, timeout=120, check=False
    )
    if probe.returncode != 0:
        last = (probe.stderr.strip().splitlines() or ["(no output)"])[-1]
        return f"ManiSkill cannot run here (no Vulkan driver? scripts/fetch_vulkan.sh): {last}"
    return None


def pytest_configure(config) -> None:
    config.addinivalue_line("markers", "needs_sim: runs ManiSkill (skipped without it; a failure under CI)")


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item) -> None:
    if item.get_closest_marker("needs_sim") is None:
        return
    reason = simulator_missing()
    if reason is None:
        return
    if os.environ.get("CI"):  # in CI the simulator is part of the setup, as the data: its absence is a failure
        pytest.fail(f"simulator unavailable: {reason}")
    pytest.skip(reason)


def rlbench_root() -> Path:
    return Path(os.environ.get("VIHE_RLBENCH_DATA", REPO.parent / "shared" / "data" / "rlbench")).resolve()


@pytest.fixture(scope="session")
def rlbench_data() -> Path:
    root = rlbench_root()
    if not (root / "open_drawer").is_dir():
        message = f"RLBench sample data not found at {root} (set VIHE_RLBENCH_DATA)"
        if os.environ.get("CI"):  # in CI the data is part of the setup: its absence is a failure
            pytest.fail(message)
        pytest.skip(message)
    return root


@pytest.fixture(scope="session")
def episode_dir(rlbench_data: Path) -> Path:
    return rlbench_data / "open_drawer" / "all_variations" / "episodes" / "episode0"


TINY = [
    *TINY_POLICY,
    "training.batch_size=2",
    "training.warmup_steps=2",
    "training.log_every=1",
]
"""Overrides that shrink cpu-small to a network that trains a step in well under a second."""


@pytest.fixture()
def tiny_run_config():
    """A training run's settings: the tiny policy and its optimisation settings."""
    from vihe.training.config import load_train_config

    return load_train_config("cpu-small", TINY)


@pytest.fixture()
def tiny_config(tiny_run_config):
    """The tiny policy's config."""
    return tiny_run_config.policy


@pytest.fixture(scope="session")
def episodes_dir(rlbench_data: Path) -> Path:
    return rlbench_data / "open_drawer" / "all_variations" / "episodes"


@pytest.fixture(scope="session")
def sample_cache(tmp_path_factory) -> Path:
    """One preprocessing cache shared by the tests of a session."""
    return tmp_path_factory.mktemp("sample-cache")
