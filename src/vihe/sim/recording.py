"""A gymnasium wrapper that records every frame of an expert's rollout (imported only with the
sim extra, which brings gymnasium)."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np


class ExpertRecorder(gym.Wrapper):
    """Calls ``snapshot(env, frames, gripper, command)`` after every reset and step of the wrapped env.

    ManiSkill's motion-planning solutions reset and step the env they are handed, so wrapping it
    records the expert's whole trajectory without touching the env itself. ``gripper`` is the
    command in force: 1 open (after a reset, or a positive last action entry), 0 closed;
    ``command`` the action sent (None after a reset).
    """

    def __init__(self, env, frames: dict, snapshot: Callable) -> None:
        super().__init__(env)
        self.frames, self.snapshot, self.gripper = frames, snapshot, 1.0

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        for values in self.frames.values():
            values.clear()
        self.gripper = 1.0
        self.snapshot(self.env, self.frames, self.gripper, None)
        return out

    def step(self, action):
        out = self.env.step(action)
        a = np.asarray(action.cpu() if hasattr(action, "cpu") else action, dtype=np.float64).reshape(-1)
        self.gripper = 1.0 if a[-1] > 0 else 0.0
        self.snapshot(self.env, self.frames, self.gripper, a)
        return out
