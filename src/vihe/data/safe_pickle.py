"""A restricted unpickler for RLBench's ``low_dim_obs.pkl``: it can build data, never run code.

RLBench pickles an ``rlbench.demo.Demo`` holding ``rlbench.backend.observation.Observation``
objects whose fields are numpy arrays, floats and dicts. Unpickling such a file with ``pickle``
imports and calls whatever globals it names, so a file from the internet could run any code.
This unpickler maps exactly those two classes to inert stand-ins, allows numpy's array and
scalar reconstruction functions, and refuses every other global with :class:`UnsafePickleError`.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from vihe.errors import EpisodeFormatError, UnsafePickleError


class PickledRecord:
    """Inert stand-in for a pickled class instance: keeps its state dict and nothing else."""

    _source_class = "?"

    def __init__(self, *args: Any, **kwargs: Any) -> None:  # called by NEWOBJ/REDUCE
        self._args = args

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots) form
            state = {**(state[0] or {}), **(state[1] or {})}
        if not isinstance(state, dict):
            raise UnsafePickleError(f"{self._source_class}: expected a dict state, got {type(state).__name__}")
        self.__dict__.update(state)


class PickledDemo(PickledRecord):
    _source_class = "rlbench.demo.Demo"


class PickledObservation(PickledRecord):
    _source_class = "rlbench.backend.observation.Observation"


def _numpy_globals() -> dict[tuple[str, str], Any]:
    allowed: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    # numpy 1.x pickles name numpy.core, numpy 2.x numpy._core; resolve both to what is installed.
    try:
        from numpy._core import multiarray, numeric  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core import multiarray, numeric  # type: ignore[no-redef]
    for module in ("numpy.core", "numpy._core"):
        allowed[(f"{module}.multiarray", "_reconstruct")] = multiarray._reconstruct
        allowed[(f"{module}.multiarray", "scalar")] = multiarray.scalar
        allowed[(f"{module}.numeric", "_frombuffer")] = numeric._frombuffer
    # dtype classes numpy >= 1.25 pickles by name (e.g. numpy.dtypes.Float64DType)
    from numpy import dtypes

    for name in dir(dtypes):
        if name.endswith("DType"):
            allowed[("numpy.dtypes", name)] = getattr(dtypes, name)
    return allowed


_ALLOWED = {
    ("rlbench.demo", "Demo"): PickledDemo,
    ("rlbench.backend.observation", "Observation"): PickledObservation,
    **_numpy_globals(),
}


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only the globals in an allow-list."""

    def __init__(self, file, source: str, allowed: dict[tuple[str, str], Any] | None = None) -> None:
        super().__init__(file)
        self._source = source
        self._allowed = _ALLOWED if allowed is None else allowed

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"{self._source}: the pickle asks for {module}.{name}, which is not allowed "
                "(only RLBench's Demo/Observation and numpy arrays are)"
            ) from None


def load_pickle(path: str | Path, allowed: dict[tuple[str, str], Any] | None = None) -> Any:
    """Unpickle ``path`` with :class:`RestrictedUnpickler`; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise EpisodeFormatError(f"{path}: file not found")
    data = path.read_bytes()
    try:
        return RestrictedUnpickler(io.BytesIO(data), str(path), allowed).load()
    except UnsafePickleError:
        raise
    except Exception as exc:  # truncated or corrupt pickles raise many different types
        raise EpisodeFormatError(f"{path}: cannot read the pickle ({type(exc).__name__}: {exc})") from exc


def load_plain_pickle(path: str | Path) -> Any:
    """Unpickle a file that may hold only builtin data (lists, strings, numbers, numpy scalars)."""
    return load_pickle(path, allowed=_numpy_globals())
