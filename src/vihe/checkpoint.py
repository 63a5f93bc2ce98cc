"""Checkpoints of a run: ``RUN_DIR/checkpoints/step_NNNNNNN/`` holding

* ``model.safetensors`` and ``config.json`` (all :meth:`VIHEPolicy.from_pretrained` needs),
* ``train_config.json``: the run's policy and optimisation settings (what ``--resume`` checks),
* ``training_state.pt``: optimizer and scheduler state and the step (tensors and plain types
  only, loaded with ``weights_only=True``).

A checkpoint folder is written under a temporary name and renamed into place; then
``RUN_DIR/latest`` (written atomically) names it. A crash at any point leaves the previous
checkpoint intact and ``latest`` pointing at a complete one.

Also here: what a policy name stands for on disk (:func:`resolve_policy_path`: the shipped
policies under :data:`PRETRAINED_DIR`) and which kind of policy a saved ``config.json`` holds
(:func:`saved_policy_type`), so that loading a policy needs nothing of the factory.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from pathlib import Path

import torch

from vihe.errors import VIHEError
from vihe.io import atomic_open

KEEP = 2

PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
"""Where the shipped policies live: ``<name>/model.safetensors`` + ``<name>/config.json``."""

DEFAULT_PRETRAINED = "vihe"
"""The shipped policy a bare ``pretrained`` names."""

LEGACY_POLICY_TYPE = "vihe"
"""The type of a saved ``config.json`` without a ``type`` key: run folders written before policies
had types hold VIHE policies (the RVT baseline included: it is VIHE's one-stage configuration)."""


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
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise VIHEError(
            f"{path}: holds objects other than tensors and plain values; refused, since loading "
            "it could run code (a training state vihe wrote never does)"
        ) from exc
    except Exception as exc:  # truncated or not a torch file at all
        raise VIHEError(f"{path}: not a readable training state ({type(exc).__name__}: {exc})") from exc
    return _checked_training_state(state, path, Path(checkpoint).name)


def _checked_training_state(state, path: Path, folder: str) -> dict:
    """``state`` if it is what :func:`save_checkpoint` writes: a step (the one the folder
    ``step_NNNNNNN`` names) and the optimizer's and scheduler's state dicts."""
    if not isinstance(state, dict) or not {"step", "optimizer", "scheduler"} <= set(state):
        keys = sorted(map(str, state)) if isinstance(state, dict) else type(state).__name__
        raise VIHEError(f"{path}: not a training state (expected step, optimizer, scheduler; got {str(keys)[:100]})")
    step = state["step"]
    if not isinstance(step, int) or isinstance(step, bool) or step < 0:
        raise VIHEError(f"{path}: step: expected a non-negative integer, got {repr(step)[:60]}")
    named = folder.rsplit("_", 1)[-1]
    if folder.startswith("step_") and named.isdigit() and int(named) != step:
        raise VIHEError(
            f"{path}: step {step}, but the checkpoint folder {folder} is step {int(named)}; the file was altered"
        )
    for key in ("optimizer", "scheduler"):
        if not isinstance(state[key], dict):
            raise VIHEError(f"{path}: {key}: expected a state dict, got {type(state[key]).__name__}")
    return state


def remove_partial_checkpoints(run_dir: str | Path) -> list[Path]:
    """Delete the temporary ``checkpoints/.step_*`` folders a killed :func:`save_checkpoint` left
    (never read: ``latest`` only names complete ones). Returns what was removed."""
    root = Path(run_dir) / "checkpoints"
    partial = sorted(p for p in root.glob(".step_*") if p.is_dir()) if root.is_dir() else []
    for folder in partial:
        shutil.rmtree(folder, ignore_errors=True)
    return partial


def load_weights(path: str | Path) -> dict:
    """The tensors of a ``model.safetensors`` file; a truncated or corrupt file, or one holding a
    NaN or infinite value (a policy with one answers NaN actions), is a clear error."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        state = load_file(str(path))
    except (SafetensorError, OSError) as exc:
        raise VIHEError(f"{path}: not a readable safetensors file ({exc})") from exc
    for name, tensor in state.items():
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            bad = int((~torch.isfinite(tensor)).sum())
            raise VIHEError(f"{path}: tensor {name} holds {bad} non-finite value(s) (NaN or inf); refused")
    return state


def load_matching(module: torch.nn.Module, weights: dict, source: str, reshaped: str = "error") -> dict:
    """Copy into ``module`` the tensors of ``weights`` it has under the same name and shape
    (``source`` names them in errors). Returns ``{"loaded", "fresh", "reshaped", "widened",
    "unused"}``, tensor names: loaded from ``weights``; the module's own not in them, left as
    initialised; of the same name and another shape, by ``reshaped``: ``error`` (default) names them
    and both shapes, ``fresh`` leaves them with the rest of their module as initialised
    (``reshaped``), ``widen`` grows them (``widened``, see :func:`widen_tensor`; a tensor that
    changed otherwise than by more input columns is an error); theirs the module has no place for (``unused``)."""
    own = module.state_dict()
    bad = [k for k, v in own.items() if k in weights and weights[k].shape != v.shape]
    if reshaped == "widen":
        if shrunk := [k for k in bad if not _grows(tuple(weights[k].shape), tuple(own[k].shape))]:
            shown = "; ".join(f"{k} {tuple(weights[k].shape)} vs {tuple(own[k].shape)}" for k in shrunk[:3])
            raise VIHEError(
                f"{source}: {len(shrunk)} tensor(s) of another shape than the source's other than more input "
                f"columns ({shown}): training.init_reshaped=widen only grows a layer's inputs; use "
                "training.init_reshaped=fresh"
            )
        widened, other = bad, []
    else:
        if bad and reshaped != "fresh":
            shown = "; ".join(f"{k} {tuple(weights[k].shape)} vs {tuple(own[k].shape)}" for k in bad[:3])
            raise VIHEError(
                f"{source}: {len(bad)} tensor(s) of another shape than this policy's ({shown}); start from "
                "weights of the same architecture, let them start fresh with training.init_reshaped=fresh, "
                "or grow them with training.init_reshaped=widen"
            )
        # A reshaped tensor's whole module starts fresh: half a layer (a norm's step count with fresh
        # statistics, a bias beside a fresh weight) is neither the source's nor a clean start.
        owners = {k.rpartition(".")[0] for k in bad}
        widened, other = [], [k for k in own if k in weights and k.rpartition(".")[0] in owners]
    loaded = [k for k in own if k in weights and k not in other and k not in widened]
    grown = {k: widen_tensor(weights[k], own[k]) for k in widened}
    module.load_state_dict({**own, **{k: weights[k] for k in loaded}, **grown})
    return {
        "loaded": loaded,
        "fresh": [k for k in own if k not in weights],
        "reshaped": other,
        "widened": widened,
        "unused": [k for k in weights if k not in own],
    }


def _grows(old: tuple, new: tuple) -> bool:
    """Only a layer's inputs grew (``[out, in, ...]``, ``in`` alone larger): what appending
    features to its input does. Any other growth (more outputs, a wider kernel, a wider norm) has
    no function-preserving copy."""
    return len(old) == len(new) >= 2 and old[0] == new[0] and old[1] < new[1] and old[2:] == new[2:]


def widen_tensor(old: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """A layer weight ``new`` (``[out, in, ...]``, more inputs than ``old``, see :func:`_grows`)
    holding ``old`` in its leading input columns and zeros in the new ones: a layer whose input
    grew by appended features (the window reader's, after the pooled ones) answers exactly as the
    source did until training moves those zeros."""
    grown = torch.zeros_like(new)
    grown[:, : old.shape[1]] = old.to(grown.dtype)
    return grown


def available_pretrained(root: Path = PRETRAINED_DIR) -> list[str]:
    """Names of the shipped policies (folders holding a config and weights)."""
    if not root.is_dir():
        return []
    return sorted(
        p.name for p in root.iterdir() if (p / "config.json").is_file() and (p / "model.safetensors").is_file()
    )


def resolve_policy_path(name_or_path: str | Path, root: Path = PRETRAINED_DIR) -> Path:
    """The folder a policy name stands for: ``pretrained`` (:data:`DEFAULT_PRETRAINED`) and
    ``pretrained:<name>`` are shipped policies under ``root``; anything else is a path."""
    text = str(name_or_path)
    if text == "pretrained" or text.startswith("pretrained:"):
        name = text.partition(":")[2] or DEFAULT_PRETRAINED
        shipped = available_pretrained(root)
        if name not in shipped:
            have = ", ".join(f"pretrained:{n}" for n in shipped) or "none in this installation"
            raise VIHEError(f"{text}: no shipped policy named {name!r} (shipped: {have})")
        return root / name
    return Path(name_or_path)


def policy_digest(name_or_path: str | Path) -> str:
    """sha256 over the weights and config of the checkpoint a policy name resolves to: the same
    policy under two names (a run's checkpoint, its shipped copy) has one digest, and new weights
    under an old name another."""
    directory = resolve_checkpoint(resolve_policy_path(name_or_path))
    weights = (directory / "model.safetensors").read_bytes()
    # The file's header is JSON whose metadata keys safetensors writes in no fixed order, so one
    # policy saved twice can differ in bytes: hash the header canonically, then the tensor data.
    size = int.from_bytes(weights[:8], "little")
    try:
        header = json.loads(weights[8 : 8 + size])
    except ValueError as exc:
        raise VIHEError(f"{directory / 'model.safetensors'}: not a safetensors file ({exc})") from exc
    digest = hashlib.sha256(json.dumps(header, sort_keys=True).encode())
    digest.update(weights[8 + size :])
    digest.update((directory / "config.json").read_bytes())
    return digest.hexdigest()


def saved_policy_type(checkpoint: str | Path) -> str:
    """The ``type`` a checkpoint folder's ``config.json`` declares (:data:`LEGACY_POLICY_TYPE`
    where it has none)."""
    path = Path(checkpoint) / "config.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise VIHEError(f"{path}: config file not found") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise VIHEError(f"{path}: not readable JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise VIHEError(f"{path}: expected a JSON object")
    kind = data.get("type", LEGACY_POLICY_TYPE)
    if not isinstance(kind, str):
        raise VIHEError(f"{path}: type: expected a string, got {kind!r}")
    return kind
