"""The openpi wire format: msgpack with numpy arrays, as ``openpi_client.msgpack_numpy`` has it.

Arrays travel as maps with *bytes* keys ``{b"__ndarray__": True, b"data", b"dtype", b"shape"}``
(``dtype`` is ``dtype.str``, data raw C-order bytes), numpy scalars as ``{b"__npgeneric__": True,
b"data", b"dtype"}``; everything else is plain msgpack. Interoperates with openpi-client both ways.

Non-obvious behaviours:
- ``decode`` is for untrusted frames: it never builds object, void/structured or sub-array dtypes
  (those could turn raw bytes into pointers), checks the byte count against the shape, and turns
  every failure into ``DecodeError``. It never unpickles or evaluates anything.
- Decoded arrays are read-only views of the frame, like openpi's; copy before writing.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import msgpack
import numpy as np

#: dtype kinds allowed on the wire: bool, ints, floats, bytes, str
SAFE_KINDS = frozenset("biufSU")
MAX_NDIM = 32


class DecodeError(ValueError):
    """A frame that is not valid openpi msgpack-numpy."""


def _pack(obj: Any):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"unsupported dtype for the wire: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__} on the wire")


def encode(obj: Any) -> bytes:
    """Python / numpy data -> one binary frame."""
    return msgpack.packb(obj, default=_pack, use_bin_type=True)


def _dtype(raw: Any) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "strict")
    if not isinstance(raw, str) or len(raw) > 16:
        raise DecodeError(f"bad dtype {raw!r}")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a deprecated spelling ('1f', ...) is refused, not warned on
        dt = np.dtype(raw)
    if (dt.kind not in SAFE_KINDS or dt.hasobject or dt.fields is not None or dt.subdtype
            or dt.itemsize == 0):
        raise DecodeError(f"dtype {raw!r} is not allowed on the wire")
    return dt


def _unpack(obj: dict):
    if b"__ndarray__" in obj:
        dt, shape, data = _dtype(obj[b"dtype"]), obj[b"shape"], obj[b"data"]
        if not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM or not all(
                type(n) is int and n >= 0 for n in shape):
            raise DecodeError(f"bad array shape {shape!r}")
        if not isinstance(data, bytes) or len(data) != math.prod(shape) * dt.itemsize:
            raise DecodeError(f"array data does not match dtype {dt.str} and shape {list(shape)}")
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if b"__npgeneric__" in obj:
        dt, data = _dtype(obj[b"dtype"]), obj[b"data"]
        if not isinstance(data, (bool, int, float, str, bytes)):
            raise DecodeError(f"bad numpy scalar {data!r}")
        if dt.kind in "iu" and not (isinstance(data, int)
                                    and np.iinfo(dt).min <= data <= np.iinfo(dt).max):
            raise DecodeError(f"numpy scalar {data!r} does not fit {dt.str}")
        with np.errstate(all="raise"):
            return dt.type(data)
    return obj


def _hook(obj: dict):
    try:
        return _unpack(obj)
    except DecodeError:
        raise
    except Exception as e:  # bad dtype strings, overflowing scalars, ...
        raise DecodeError(f"{type(e).__name__}: {e}") from None


def decode(frame: bytes) -> Any:
    """One binary frame -> Python / numpy data; raises DecodeError on anything malformed."""
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        raise DecodeError(f"expected a binary frame, got {type(frame).__name__}")
    try:
        return msgpack.unpackb(frame, object_hook=_hook, raw=False)
    except DecodeError:
        raise
    except Exception as e:  # ExtraData, StackError, UnicodeDecodeError, ValueError, ...
        raise DecodeError(f"malformed msgpack frame: {type(e).__name__}: {e}") from None
