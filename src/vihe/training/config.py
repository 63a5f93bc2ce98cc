"""The settings of a training run, apart from the policy's: a :class:`TrainConfig` pairs the
policy's config (what ``from_pretrained`` needs) with the optimisation settings (what only the
run needs), as LeRobot's ``configs/train.py`` keeps them apart from a policy's config.

Overrides keep one syntax: ``training.<key>=value`` sets an optimisation setting, anything else
(``network.dim=64``, ``workspace=[...]``) the policy's config. Each checkpoint of a run holds
``config.json`` (the policy) and ``train_config.json`` (both, as run).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from vihe.config import apply_overrides, from_dict
from vihe.errors import ConfigError
from vihe.policies.vihe.configuration import PRESETS, VIHEConfig, load_config

TRAIN_CONFIG_FILE = "train_config.json"


@dataclass(frozen=True)
class TrainingConfig:
    """Optimisation.

    Attributes:
        batch_size: samples per step per process (DDP multiplies by the world size).
        lr: peak learning rate after warm-up; cosine decay to ``lr * final_lr_fraction``. The
            paper's 2.4e-3 is 1e-4 x its global batch of 24 (LAMB's linear scaling rule).
        optimizer: ``lamb`` (pytorch-optimizer) or ``adamw``.
        precision: ``bf16`` autocast, ``fp32``, or ``auto``: bf16 where the device multiplies bf16
            natively (CUDA with bf16, CPUs with AMX or AVX512-BF16), else fp32. On an AVX2-only CPU
            a bf16 matmul is emulated and ~400x slower than fp32 (``benchmarks/train_throughput.py``).
        val_every, save_every, log_every: steps between validation, checkpoints and log lines.
        init_from: weights to start from instead of a random initialisation: ``pretrained``,
            ``pretrained:<name>``, a run or a checkpoint folder (``vihe train --init``). Tensors the
            policy shares with it (same name and shape) start from it, the others (a head a switch
            adds) fresh; the optimiser and the schedule start fresh. The run folder's
            ``init_from.json`` says what came from where.
        init_reshaped: a tensor of ``init_from`` whose shape differs from the policy's (a head a
            switch widens): ``error`` (default: most often the wrong architecture) or ``fresh``
            (it starts as initialised, and ``init_from.json`` lists it) or ``widen``: a layer whose
            inputs grew (nothing else may differ) keeps the source's weights on its old inputs and
            starts the new ones at zero, so a switch that appends features to a head's input (the
            ``conv`` and ``window`` rotation readers) starts from a policy that answers exactly as
            the source did; ``init_from.json`` lists them as ``widened``.
        decision_weights: how likely a sample of an episode's decision 0, 1, ... is drawn against
            a sample of any later decision (weight 1); empty (the default): every sample alike. In
            a task whose instruction picks one of several objects, the decisions that approach the
            object are the only ones that depend on the words (with it in hand, every instruction
            asks for the same motion), so with uniform draws only those (a third to a half of the
            samples) teach the words.
    """

    batch_size: int = 3
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 2000
    final_lr_fraction: float = 0.0
    optimizer: Literal["lamb", "adamw"] = "lamb"
    grad_clip: float = 1.0
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    seed: int = 0
    log_every: int = 10
    val_every: int = 500
    save_every: int = 500
    init_from: str | None = None
    init_reshaped: Literal["error", "fresh", "widen"] = "error"
    decision_weights: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not all(0 < w < float("inf") for w in self.decision_weights):
            raise ConfigError(
                f"training.decision_weights: expected finite weights > 0, got {list(self.decision_weights)}"
            )
        if self.batch_size < 1:
            raise ConfigError(f"training.batch_size: expected >= 1, got {self.batch_size}")
        if self.lr <= 0:
            raise ConfigError(f"training.lr: expected > 0, got {self.lr}")
        for name in ("warmup_steps", "val_every", "save_every", "log_every"):
            if getattr(self, name) < 0:
                raise ConfigError(f"training.{name}: expected >= 0, got {getattr(self, name)}")


# Measured on the fixed offline protocol (experiments/learning_fixes): LAMB at 1e-3 leaves the translation
# heatmaps near uniform for hundreds of steps; at equal samples (its lr_sweep.py) batch 4
# beats 8, lr 3e-3 ties 6e-3 and beats 1.5e-3, and 100 warm-up steps do what 300 do.
_CPU_SMALL = TrainingConfig(batch_size=4, lr=3e-3, warmup_steps=100, val_every=200, save_every=200)

TRAINING_PRESETS: dict[str, TrainingConfig] = {
    "paper": TrainingConfig(),
    "rvt": TrainingConfig(),
    "cpu-small": _CPU_SMALL,
    "rvt-small": _CPU_SMALL,  # like for like with cpu-small
}
"""The optimisation settings each policy preset (:data:`PRESETS`) trains with by default."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run's settings: ``policy`` (saved as each checkpoint's ``config.json``) and
    ``training`` (saved with it in ``train_config.json``)."""

    policy: VIHEConfig = field(default_factory=VIHEConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)

    def override(self, overrides: list[str]) -> TrainConfig:
        """``training.*`` items change the optimisation settings, the others the policy's config."""
        ours = [o for o in overrides if o.strip().startswith("training.")]
        theirs = [o for o in overrides if not o.strip().startswith("training.")]
        training = apply_overrides(self, ours).training if ours else self.training
        return TrainConfig(apply_overrides(self.policy, theirs), training)


def _from_file(path: Path) -> TrainConfig:
    """A ``train_config.json`` (``policy`` + ``training``) or a policy config JSON, which may
    carry a ``training`` section (as configs of version <= 3 did)."""
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a JSON object")
    try:
        if "policy" in data:
            return from_dict(TrainConfig, data)
        training = data.pop("training", {})
        return TrainConfig(from_dict(VIHEConfig, data), from_dict(TrainingConfig, _legacy(training), "training"))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def _legacy(training: dict) -> dict:
    # ``num_workers`` was read nowhere; configs of version <= 3 still carry it.
    return {k: v for k, v in training.items() if k != "num_workers"} if isinstance(training, dict) else training


def load_train_config(name_or_path: str | Path, overrides: list[str] | None = None) -> TrainConfig:
    """A preset name (the policy preset and its :data:`TRAINING_PRESETS`) or a JSON file, plus overrides."""
    name = str(name_or_path)
    if name in PRESETS:
        config = TrainConfig(load_config(name), TRAINING_PRESETS[name])
    elif Path(name).is_file():
        config = _from_file(Path(name))
    else:
        raise ConfigError(f"config {name!r}: not a preset ({', '.join(PRESETS)}) and no such JSON file")
    return config.override(list(overrides or []))


def saved_training_settings(checkpoint: str | Path) -> TrainingConfig:
    """The optimisation settings a checkpoint was trained with: its ``train_config.json``, or for
    a checkpoint of a version <= 3 config, the ``training`` section of its ``config.json``."""
    checkpoint = Path(checkpoint)
    saved = checkpoint / TRAIN_CONFIG_FILE
    if saved.is_file():
        return _from_file(saved).training
    data = json.loads((checkpoint / "config.json").read_text())
    if "training" not in data:
        raise ConfigError(f"{checkpoint}: no {TRAIN_CONFIG_FILE} and no training section in config.json")
    return from_dict(TrainingConfig, _legacy(data["training"]), "training")


def load_run_config(checkpoint: str | Path, overrides: list[str] | None = None) -> TrainConfig:
    """The settings a checkpoint was trained with (to ``--resume`` it), plus overrides."""
    from vihe.policies.vihe.configuration import load_saved_config

    checkpoint = Path(checkpoint)
    policy = load_saved_config(checkpoint / "config.json")
    return TrainConfig(policy, saved_training_settings(checkpoint)).override(list(overrides or []))


__all__ = [
    "TRAINING_PRESETS",
    "TRAIN_CONFIG_FILE",
    "TrainConfig",
    "TrainingConfig",
    "load_run_config",
    "load_train_config",
    "saved_training_settings",
]
