"""``experiments/training_speed/training_losses.py``: a resumed run's sittings read as one series, averaged per
window of steps."""

from __future__ import annotations

import os

import pytest

from experiments.training_speed.training_losses import scalar_series, window_means


def _write(folder, values: dict[int, float], mtime: float) -> None:
    """One sitting's events file (renamed: two writers in the same second would share a name)."""
    from tensorboardX import SummaryWriter

    writer = SummaryWriter(str(folder))
    for step, value in values.items():
        writer.add_scalar("train/loss", value, step)
    writer.close()
    for path in folder.glob("events.out.tfevents.*"):
        if "sitting" not in path.name:
            os.utime(path, (mtime, mtime))
            path.rename(path.with_name(f"{path.name}.sitting{int(mtime)}"))


def test_sittings_join_and_a_step_logged_twice_keeps_its_latest_value(tmp_path):
    board = tmp_path / "run" / "tensorboard"
    board.mkdir(parents=True)
    _write(board, {1: 4.0, 2: 3.0, 3: 9.0}, mtime=1000.0)  # died after step 2's checkpoint
    _write(board, {3: 2.0, 4: 1.0}, mtime=2000.0)  # resumed at step 3
    series = scalar_series(tmp_path / "run", ["train/loss", "train/other"])
    assert series["train/loss"] == {1: 4.0, 2: 3.0, 3: 2.0, 4: 1.0}
    assert series["train/other"] == {}


def test_window_means_cover_whole_windows_only():
    series = {s: float(s) for s in range(1, 8)}  # steps 1..7
    assert window_means(series, 3) == {3: 2.0, 6: 5.0}  # 7 alone is no whole window
    assert window_means({}, 3) == {}


def test_a_run_without_events_is_named(tmp_path):
    with pytest.raises(SystemExit, match="no TensorBoard events"):
        scalar_series(tmp_path, ["train/loss"])
