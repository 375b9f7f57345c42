"""The wire format of openpi's websocket protocol: msgpack, with numpy arrays as tagged maps.

An array travels as `{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": shape}` and a numpy
scalar as `{b"__npgeneric__": True, b"data": item, b"dtype": dtype.str}`, exactly as `openpi_client.msgpack_numpy`
writes and reads them (docs/serving.md), so either side can be openpi's. Object, void and char arrays are refused
(openpi does the same: nothing on the wire may need pickle).
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np


class WireError(ValueError):
    """A frame that is not a message of the protocol; the message says what was wrong."""


def _pack(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in "VOc":
        raise WireError(f"cannot send an array of dtype {obj.dtype} (only numeric and bool arrays travel)")
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": arr.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _unpack(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        try:
            dtype = np.dtype(obj[b"dtype"])
            if dtype.kind in "VOc":
                raise TypeError(f"dtype {dtype}")
            return np.ndarray(buffer=obj[b"data"], dtype=dtype, shape=tuple(obj[b"shape"]))
        except (KeyError, TypeError, ValueError) as e:
            raise WireError(f"message: a malformed array ({e})") from None
    if b"__npgeneric__" in obj:
        try:
            return np.dtype(obj[b"dtype"]).type(obj[b"data"])
        except (KeyError, TypeError, ValueError) as e:
            raise WireError(f"message: a malformed numpy scalar ({e})") from None
    return obj


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_pack)


def unpackb(data: bytes) -> Any:
    """The message in a binary frame; `WireError` if it is not msgpack or holds a malformed array."""
    if not isinstance(data, bytes | bytearray | memoryview):
        kind = "text" if isinstance(data, str) else type(data).__name__
        raise WireError(f"message: expected a binary frame of msgpack, got a {kind} frame")
    try:
        # arrays are read-only views into the frame: copy before writing into one
        return msgpack.unpackb(data, object_hook=_unpack)
    except WireError:
        raise
    except (msgpack.UnpackException, ValueError, TypeError) as e:
        raise WireError(f"message: not msgpack ({type(e).__name__}{f': {e}' if str(e) else ''})") from None
