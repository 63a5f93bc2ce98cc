"""Checkpoints of a run: ``RUN_DIR/checkpoints/step_NNNNNNN/`` holding

* ``model.safetensors`` and ``config.json`` (all :meth:`VIHEPolicy.from_pretrained` needs),
* ``train_config.json``: the run's policy and optimisation settings (what ``--resume`` checks),
* ``training_state.pt``: optimizer and scheduler state and the step (tensors and plain types
  only, loaded with ``weights_only=True``).

A checkpoint folder is written under a temporary name and renamed into place; then
``RUN_DIR/latest`` (written atomically) names it. A crash at any point leaves the previous
checkpoint intact and ``latest`` pointing at a complete one.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import torch

from vihe.errors import VIHEError
from vihe.io import atomic_open

KEEP = 2


def save_checkpoint(
    run_dir: str | Path,
    policy,
    optimizer,
    scheduler,
    step: int,
    extra: dict | None = None,
    keep_every: int = 0,
    run_config=None,
) -> Path:
    """Write checkpoint ``step`` (with ``run_config``, a run's
    :class:`~vihe.training.config.TrainConfig`, as ``train_config.json``); keep the newest
    :data:`KEEP` and, with ``keep_every`` > 0, every step that is a multiple of it (the milestones
    a learning curve evaluates later)."""
    run_dir = Path(run_dir)
    root = run_dir / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    name = f"step_{step:07d}"
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=root))
    try:
        policy.save_pretrained(tmp)
        if run_config is not None:
            from vihe.config import save_json

            save_json(run_config, tmp / "train_config.json")
        state = {
            "step": step,
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "extra": extra or {},
        }
        with atomic_open(tmp / "training_state.pt") as handle:
            torch.save(state, handle)
        final = root / name
        if final.exists():
            shutil.rmtree(final)
        tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    with atomic_open(run_dir / "latest", "w") as handle:
        handle.write(name + "\n")
    for old in sorted(p for p in root.glob("step_*") if p.is_dir())[:-KEEP]:
        if keep_every > 0 and int(old.name.rsplit("_", 1)[-1]) % keep_every == 0:
            continue
        shutil.rmtree(old, ignore_errors=True)
    return final


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint folder itself, or the one a run folder's ``latest`` names."""
    path = Path(path)
    if (path / "model.safetensors").is_file() and (path / "config.json").is_file():
        return path
    latest = path / "latest"
    if latest.is_file():
        target = path / "checkpoints" / latest.read_text().strip()
        if (target / "model.safetensors").is_file():
            return target
        raise VIHEError(f"{latest}: names {target}, which has no model.safetensors")
    if not path.exists():
        raise VIHEError(f"{path}: no such run or checkpoint folder")
    raise VIHEError(
        f"{path}: no checkpoint here (expected model.safetensors + config.json, or a run folder with 'latest')"
    )


def load_training_state(checkpoint: Path) -> dict:
    path = Path(checkpoint) / "training_state.pt"
    if not path.is_file():
        raise VIHEError(f"{path}: missing; this checkpoint cannot be resumed")
    import pickle

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise VIHEError(
            f"{path}: holds objects other than tensors and plain values; refused, since loading "
            "it could run code (a training state vihe wrote never does)"
        ) from exc
    except Exception as exc:  # truncated or not a torch file at all
        raise VIHEError(f"{path}: not a readable training state ({type(exc).__name__}: {exc})") from exc


def load_weights(path: str | Path) -> dict:
    """The tensors of a ``model.safetensors`` file; a truncated or corrupt file is a clear error."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except (SafetensorError, OSError) as exc:
        raise VIHEError(f"{path}: not a readable safetensors file ({exc})") from exc
