"""Policy types: the ``type`` a saved ``config.json`` declares, and the class that loads it.

A policy class registers itself under its type (:func:`register_policy`, as LeRobot's
``PreTrainedConfig.register_subclass``); :func:`get_policy_class` (LeRobot's
``get_policy_class``) returns it, importing the module of a built-in type
(:data:`POLICY_MODULES`) only when a config names it, so resolving a name does not import every
kind of policy. A saved config without ``type`` is VIHE's
(:data:`vihe.checkpoint.LEGACY_POLICY_TYPE`).
"""

from __future__ import annotations

import importlib
from pathlib import Path

from vihe.errors import VIHEError

POLICY_MODULES: dict[str, str] = {"vihe": "vihe.policies.vihe.policy"}
"""Built-in types and the module whose import registers each (the RVT baseline is ``vihe``:
VIHE's one-stage configuration)."""

_registered: dict[str, type] = {}


def register_policy(policy_type: str):
    """Class decorator: ``cls`` loads saved configs whose ``type`` is ``policy_type`` (it must
    have ``from_pretrained(path, device=None, overrides=None)``); sets ``cls.policy_type``."""

    def register(cls: type) -> type:
        known = _registered.get(policy_type)
        # The same class again (its module reloaded) replaces itself; another class is a clash.
        if known is not None and (known.__module__, known.__qualname__) != (cls.__module__, cls.__qualname__):
            raise ValueError(f"policy type {policy_type!r}: already registered by {known.__qualname__}")
        cls.policy_type = policy_type
        _registered[policy_type] = cls
        return cls

    return register


def known_policy_types() -> list[str]:
    """Every type this installation can load (built-in or registered)."""
    return sorted({*POLICY_MODULES, *_registered})


def get_policy_class(policy_type: str, source: str | Path | None = None) -> type:
    """The class registered for ``policy_type``; ``source``: the file that names it (for the error)."""
    if policy_type not in _registered and policy_type in POLICY_MODULES:
        importlib.import_module(POLICY_MODULES[policy_type])
    if policy_type not in _registered:
        where = f"{source}: " if source is not None else ""
        raise VIHEError(f"{where}unknown policy type {policy_type!r} (known types: {', '.join(known_policy_types())})")
    return _registered[policy_type]
