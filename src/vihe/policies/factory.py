"""One place that turns a name into a policy: ``make_policy("runs/x")``.

Accepted names: a run folder (its latest checkpoint), a checkpoint folder, ``pretrained`` (the
shipped VIHE policy), ``pretrained:<name>`` (another shipped one, e.g. ``pretrained:rvt``),
``oracle`` (the simulator's expert keyframes replayed: :class:`vihe.sim.oracle.OraclePolicy`) and
``ws://host:port`` (a policy server's client: :class:`vihe.serving.PolicyClient`).

A saved policy is loaded by the class its ``config.json``'s ``type`` names
(:mod:`vihe.policies.registry`; no ``type``: VIHE, as older run folders are); where names and
checkpoints point on disk is :mod:`vihe.checkpoint`'s. Each kind's module is imported only when
a name asks for it.
"""

from __future__ import annotations

from pathlib import Path

from vihe.checkpoint import resolve_checkpoint, resolve_policy_path, saved_policy_type
from vihe.errors import VIHEError
from vihe.policies.base import Policy
from vihe.policies.registry import get_policy_class


def make_policy(
    name_or_path: str | Path,
    device=None,
    overrides: list[str] | None = None,
    oracle_frame: str = "object",
    token: str | None = None,
) -> Policy:
    """Load the policy ``name_or_path`` names onto ``device`` (``overrides``: config changes for
    acting, e.g. ``inference_stages=1``; ``oracle_frame``: how the oracle aims held objects;
    ``token``: a policy server's)."""
    if str(name_or_path).startswith(("ws://", "wss://")):
        if overrides:
            raise VIHEError(f"{name_or_path}: a served policy's config is the server's (--set {' '.join(overrides)})")
        from vihe.serving.client import PolicyClient

        return PolicyClient(str(name_or_path), token=token)
    if str(name_or_path) == "oracle":
        if overrides:
            raise VIHEError(f"oracle: it has no config to change (--set {' '.join(overrides)})")
        from vihe.sim.oracle import OraclePolicy

        return OraclePolicy(oracle_frame)
    directory = resolve_checkpoint(resolve_policy_path(name_or_path))
    policy_class = get_policy_class(saved_policy_type(directory), directory / "config.json")
    return policy_class.from_pretrained(directory, device=device, overrides=overrides)
