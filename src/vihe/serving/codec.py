"""msgpack messages with numpy arrays in openpi-client's encoding, and nothing that runs code.

An array is a map ``{"__ndarray__": true, "data": <raw bytes>, "dtype": "<f4", "shape": [..]}``
(openpi-client's ``msgpack_numpy``, which packs the keys as byte strings: both forms are read;
replies use its byte-string form, so its unpacker turns them back into arrays). A numpy scalar is
``{"__npgeneric__": true, "data": <value>, "dtype": ..}``. Object, void (structured) and complex
dtypes are refused both ways, msgpack extension types are refused, and nothing is unpickled.
"""

from __future__ import annotations

import math
import reprlib

import msgpack
import numpy as np

from vihe.errors import VIHEError

REFUSED_KINDS = {"O": "object", "V": "void/structured", "c": "complex"}
QUOTE_CHARS = 200
"""The most characters of a bad value an error message quotes (a reply never amplifies its request)."""

_REPR = reprlib.Repr()  # depth- and length-limited (a 1000-level nested list is no RecursionError)
_REPR.maxlevel, _REPR.maxdict, _REPR.maxlist, _REPR.maxstring, _REPR.maxother = 3, 4, 8, 120, 60


def quote(value, limit: int = QUOTE_CHARS) -> str:
    """A short repr of ``value`` for an error message: at most ``limit`` characters, ending in
    ``...`` where cut; arrays by dtype and shape. Safe for any decoded value (huge or deeply nested)."""
    if isinstance(value, np.ndarray):
        text = f"array of dtype {value.dtype.str} and shape {tuple(value.shape)}"
    else:
        text = _REPR.repr(value[: 4 * limit] if isinstance(value, (str, bytes)) else value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class CodecError(VIHEError, ValueError):
    """A message that is not msgpack, or an array map that does not describe a plain array."""

    def __init__(self, message: str) -> None:
        super().__init__(message, param="frame")


def _dtype(text, where: str) -> np.dtype:
    if isinstance(text, bytes):
        text = text.decode("ascii", "replace")
    if not isinstance(text, str) or len(text) > 8:
        raise CodecError(f"{where}: dtype must be a numpy dtype string such as '<f4', got {quote(text)}")
    try:
        dtype = np.dtype(text)
    except Exception as exc:  # numpy raises TypeError, ValueError or SyntaxError for a bad string
        raise CodecError(f"{where}: {text!r} is not a numpy dtype") from exc
    if dtype.kind in REFUSED_KINDS:
        raise CodecError(f"{where}: {REFUSED_KINDS[dtype.kind]} dtype {text!r} is refused")
    return dtype


def _get(obj: dict, key: str):
    return obj[key] if key in obj else obj.get(key.encode())


def _object_hook(obj: dict):
    if _get(obj, "__ndarray__") is True:
        dtype = _dtype(_get(obj, "dtype"), "array")
        shape, data = _get(obj, "shape"), _get(obj, "data")
        if not isinstance(shape, (list, tuple)) or not all(isinstance(n, int) and n >= 0 for n in shape):
            raise CodecError(f"array: shape must be a list of non-negative integers, got {quote(shape)}")
        if not isinstance(data, bytes):
            raise CodecError(f"array: data must be raw bytes, got {type(data).__name__}")
        if math.prod(shape) * dtype.itemsize != len(data):
            raise CodecError(
                f"array: {len(data)} bytes do not hold shape {quote(list(shape))} of dtype {dtype.str} "
                f"({quote(math.prod(shape) * dtype.itemsize)} bytes)"
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if _get(obj, "__npgeneric__") is True:
        return _dtype(_get(obj, "dtype"), "scalar").type(_get(obj, "data"))
    return obj


def _refuse_ext(code: int, data: bytes):
    raise CodecError(f"msgpack extension type {code} is not part of the protocol")


def _default(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in REFUSED_KINDS:
        raise CodecError(f"{REFUSED_KINDS[obj.dtype.kind]} dtype {obj.dtype.str} cannot be sent")
    if isinstance(obj, np.ndarray):
        array = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": array.tobytes(), b"dtype": array.dtype.str, b"shape": list(array.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    raise CodecError(f"cannot encode {type(obj).__name__}")


def packb(obj) -> bytes:
    """``obj`` (dicts, lists, str, numbers, bools, None, numpy arrays and scalars) as msgpack bytes."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpackb(data: bytes):
    """The message in ``data``; arrays come back as read-only numpy arrays."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"expected a binary frame of msgpack, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_object_hook, ext_hook=_refuse_ext, raw=False, strict_map_key=False)
    except CodecError:
        raise
    except (ValueError, TypeError, OverflowError, RecursionError, msgpack.exceptions.UnpackException) as exc:
        # numpy's scalar constructors raise OverflowError (np.int8(1000)); a StackError is a
        # message nested deeper than msgpack's stack
        raise CodecError(f"not a msgpack message ({type(exc).__name__}: {quote(str(exc))})") from exc
