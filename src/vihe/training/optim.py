"""Optimiser and learning-rate schedule: LAMB (pytorch-optimizer) or AdamW, warm-up then cosine."""

from __future__ import annotations

import math

import torch

from vihe.policies.vihe.configuration import TrainingConfig


def build_optimizer(params, config: TrainingConfig) -> torch.optim.Optimizer:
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


def build_scheduler(optimizer, config: TrainingConfig, total_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    # A run shorter than 5 warm-ups warms up over its first fifth, so it still reaches the peak LR.
    warmup = min(config.warmup_steps, total_steps // 5)
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: warmup_cosine(s, total_steps, warmup, config.final_lr_fraction)
    )
