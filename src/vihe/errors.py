"""Project exceptions: every error names the file, the field and what was expected."""

from __future__ import annotations


class VIHEError(Exception):
    """Base class of every error this package raises on purpose.

    ``param``: the library parameter the message starts with (``steps: expected >= 1``); the
    command line names its own flag for it instead (``--steps: ...``), so library messages never
    speak of flags a Python caller does not have.
    """

    def __init__(self, message: str = "", param: str | None = None) -> None:
        super().__init__(message)
        self.param = param


class EpisodeFormatError(VIHEError):
    """An episode folder or one of its files is missing, corrupt or inconsistent."""


class UnsafePickleError(EpisodeFormatError):
    """A pickle asked for a global that the restricted unpickler does not allow."""


class ConfigError(VIHEError):
    """A configuration key is unknown or a value has the wrong type or range."""


class ShapeError(VIHEError, ValueError):
    """A tensor or array argument has the wrong shape."""


def check_shape(name: str, shape: tuple[int, ...], expected: tuple[int | None, ...]) -> None:
    """Raise :class:`ShapeError` unless ``shape`` matches ``expected`` (``None`` = any size).

    A leading ``...`` is not supported on purpose: callers state the full rank.
    """
    if len(shape) != len(expected) or any(e is not None and s != e for s, e in zip(shape, expected)):
        want = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {tuple(shape)}")
