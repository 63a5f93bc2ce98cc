"""The wire encoding: openpi-client's array maps both ways, and nothing that can run code."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy

from vihe.serving.codec import CodecError, packb, unpackb


def test_arrays_round_trip_with_openpi_clients_encoding_in_both_directions():
    message = {
        "rgb": np.arange(24, dtype=np.uint8).reshape(2, 4, 3),
        "depth": np.array([[0.5, np.nan]], dtype=np.float32),
        "pose": np.arange(7, dtype=np.float64),
        "step": np.int64(3),
        "open": np.bool_(True),
        "nested": {"ids": [1, "two", None]},
    }
    theirs = unpackb(msgpack_numpy.packb(message))  # openpi packs keys as byte strings
    ours = msgpack_numpy.unpackb(packb(message))  # and reads our replies back as arrays
    for decoded in (theirs, ours, unpackb(packb(message))):
        for key in ("rgb", "depth", "pose"):
            assert decoded[key].dtype == message[key].dtype
            np.testing.assert_array_equal(decoded[key], message[key])
        assert decoded["step"] == 3 and bool(decoded["open"]) is True and decoded["nested"] == {"ids": [1, "two", None]}
    # The same map written with string keys (another client's choice) reads the same.
    as_strings = {"__ndarray__": True, "data": b"\x01\x00\x02\x00", "dtype": "<u2", "shape": [2]}
    np.testing.assert_array_equal(unpackb(msgpack.packb({"a": as_strings}))["a"], [1, 2])


@pytest.mark.parametrize("dtype", [object, "V8", np.complex64])
def test_object_void_and_complex_arrays_are_refused_both_ways(dtype):
    array = np.zeros(2, dtype=dtype)
    with pytest.raises(CodecError, match="dtype"):
        packb({"x": array})
    forged = msgpack.packb({"x": {"__ndarray__": True, "data": b"\0" * 16, "dtype": array.dtype.str, "shape": [2]}})
    with pytest.raises(CodecError, match="refused"):
        unpackb(forged)


@pytest.mark.parametrize(
    "payload, match",
    [
        (b"\xc1not msgpack", "not a msgpack message"),
        (msgpack.packb({"x": 1}) + b"trailing", "not a msgpack message"),
        (msgpack.packb(msgpack.ExtType(42, b"os.system")), "extension type 42"),
        (
            msgpack.packb({"x": {"__ndarray__": True, "data": b"\0" * 3, "dtype": "<f4", "shape": [1]}}),
            "3 bytes do not hold shape",
        ),
        (msgpack.packb({"x": {"__ndarray__": True, "data": b"", "dtype": "nope", "shape": [0]}}), "not a numpy dtype"),
        (msgpack.packb({"x": {"__ndarray__": True, "data": b"", "dtype": "<f4", "shape": [-1]}}), "non-negative"),
    ],
)
def test_malformed_messages_are_codec_errors(payload, match):
    with pytest.raises(CodecError, match=match):
        unpackb(payload)
    with pytest.raises(CodecError, match="binary frame"):
        unpackb("a text frame")
