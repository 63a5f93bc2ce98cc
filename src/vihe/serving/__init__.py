"""Serving a policy to a robot: the ``vihe/1`` WebSocket protocol, its server and its client."""

from vihe.serving.client import PolicyClient, ServerError

__all__ = ["PolicyClient", "ServerError"]
