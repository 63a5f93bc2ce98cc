"""One place that turns a name into a policy: ``make_policy("runs/x")``.

Accepted names: a run folder (its latest checkpoint), a checkpoint folder, ``pretrained`` (the
shipped VIHE policy), ``pretrained:<name>`` (another shipped one, e.g. ``pretrained:rvt``) and
``oracle`` (the simulator's expert keyframes replayed: :class:`vihe.sim.oracle.OraclePolicy`) and
``ws://host:port`` (a policy server's client: :class:`vihe.serving.PolicyClient`).
Shipped policies live in ``vihe/pretrained/<name>/`` (``model.safetensors`` + ``config.json``).
"""

from __future__ import annotations

from pathlib import Path

from vihe.errors import VIHEError
from vihe.policies.base import Policy

PRETRAINED_DIR = Path(__file__).resolve().parents[1] / "pretrained"
DEFAULT_PRETRAINED = "vihe"


def available_pretrained(root: Path = PRETRAINED_DIR) -> list[str]:
    """Names of the shipped policies (folders holding a config and weights)."""
    if not root.is_dir():
        return []
    return sorted(
        p.name for p in root.iterdir() if (p / "config.json").is_file() and (p / "model.safetensors").is_file()
    )


def resolve_policy_path(name_or_path: str | Path, root: Path = PRETRAINED_DIR) -> Path:
    """The folder a policy name stands for (a shipped policy's, or the path itself)."""
    text = str(name_or_path)
    if text == "pretrained" or text.startswith("pretrained:"):
        name = text.partition(":")[2] or DEFAULT_PRETRAINED
        shipped = available_pretrained(root)
        if name not in shipped:
            have = ", ".join(f"pretrained:{n}" for n in shipped) or "none in this installation"
            raise VIHEError(f"{text}: no shipped policy named {name!r} (shipped: {have})")
        return root / name
    return Path(name_or_path)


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
    from vihe.policies.vihe.policy import VIHEPolicy

    # Every saved policy today is a VIHEPolicy (the RVT baseline is its one-stage configuration).
    return VIHEPolicy.from_pretrained(resolve_policy_path(name_or_path), device=device, overrides=overrides)
