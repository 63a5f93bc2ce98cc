"""Optimiser, learning-rate schedule (LAMB or AdamW, warm-up then cosine) and training precision."""

from __future__ import annotations

import functools
import math
from contextlib import nullcontext
from pathlib import Path
from typing import Protocol

import torch


class OptimizerSettings(Protocol):
    """What the optimiser and the schedule read from a training config (any policy's)."""

    optimizer: str
    lr: float
    weight_decay: float
    warmup_steps: int
    final_lr_fraction: float


def build_optimizer(params, config: OptimizerSettings) -> torch.optim.Optimizer:
    params = [p for p in params if p.requires_grad]
    if config.optimizer == "lamb":
        from pytorch_optimizer import Lamb

        # Gradient clipping is done by the loop (``grad_clip``), so LAMB's own is off.
        return Lamb(params, lr=config.lr, weight_decay=config.weight_decay, max_grad_norm=0.0)
    return torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)


def warmup_cosine(step: int, total: int, warmup: int, final_fraction: float) -> float:
    """LR multiplier: linear 0 -> 1 over ``warmup`` steps, then cosine to ``final_fraction`` at ``total``."""
    if warmup and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / span)
    return final_fraction + (1 - final_fraction) * 0.5 * (1 + math.cos(math.pi * progress))


def build_scheduler(optimizer, config: OptimizerSettings, total_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    # A run shorter than 5 warm-ups warms up over its first fifth, so it still reaches the peak LR.
    warmup = min(config.warmup_steps, total_steps // 5)
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: warmup_cosine(s, total_steps, warmup, config.final_lr_fraction)
    )


@functools.lru_cache(maxsize=1)
def cpu_has_native_bf16() -> bool:
    """Whether this CPU multiplies bf16 in hardware (AMX or AVX512-BF16 in /proc/cpuinfo)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, device: torch.device) -> str:
    """``auto`` -> ``bf16`` where ``device`` has native bf16 arithmetic, else ``fp32``."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    if device.type == "cpu":
        return "bf16" if cpu_has_native_bf16() else "fp32"
    return "fp32"


def autocast_for(precision: str, device: torch.device):
    """The autocast context of a training step (a no-op for fp32)."""
    if resolve_precision(precision, device) == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return nullcontext()
