"""The openpi wire format: msgpack with numpy arrays, as ``openpi_client.msgpack_numpy`` has it.

Arrays travel as maps with *bytes* keys ``{b"__ndarray__": True, b"data", b"dtype", b"shape"}``
(``dtype`` is ``dtype.str``, data raw C-order bytes), numpy scalars as ``{b"__npgeneric__": True,
b"data", b"dtype"}``; everything else is plain msgpack. Interoperates with openpi-client both ways.

Non-obvious behaviours:
- ``decode`` is for untrusted frames: it never builds object, void/structured or sub-array dtypes
  (those could turn raw bytes into pointers), checks the byte count against the shape, and turns
  every failure into ``DecodeError``. It never unpickles or evaluates anything.
- ``decode`` bounds what one frame can build (``Limits``): each array, map, string and ext
  length, and the elements of the whole frame, so a frame of a few MiB cannot become millions
  of Python objects. ``OBSERVATION`` (what ``bench serve`` takes from a client) is far above any
  observation; ``SERVER_FRAME`` (what ``remote`` takes from a server: metadata, replies) is
  roomier. A frame past a limit is a ``DecodeError`` that names the limit.
- Decoded arrays are read-only views of the frame, like openpi's; copy before writing.
"""

from __future__ import annotations

import dataclasses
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


@dataclasses.dataclass(frozen=True)
class Limits:
    """What one frame may hold. ``max_elements`` counts every value inside a container (a map
    entry counts twice: key and value); the others are msgpack's own per-object limits.
    Array payloads travel as one bin object, so they cost one element whatever their size."""

    max_elements: int
    max_array_len: int
    max_map_len: int
    max_str_len: int
    max_ext_len: int = 0  # openpi sends no ext types (a timestamp would be one)


#: a client's observation: a map of a few images, a state vector and a prompt (~50 elements)
OBSERVATION = Limits(max_elements=4_096, max_array_len=1_024, max_map_len=256,
                     max_str_len=64 << 10)
#: a server's metadata frame or reply (openpi's metadata may hold norm stats, nested maps)
SERVER_FRAME = Limits(max_elements=262_144, max_array_len=65_536, max_map_len=4_096,
                      max_str_len=1 << 20)


class _Budget:
    """msgpack hooks that count the elements built so far and stop the unpacking past the limit
    (a hook runs when its container is complete, so at most one container over the limit is
    built before it stops)."""

    __slots__ = ("left", "limit")

    def __init__(self, limit: int):
        self.left = self.limit = limit

    def _spend(self, n: int) -> None:
        self.left -= n
        if self.left < 0:
            raise DecodeError(f"frame holds more than {self.limit:,} elements")

    def list_hook(self, obj: list):
        self._spend(len(obj))
        return obj

    def object_hook(self, obj: dict):
        self._spend(2 * len(obj))
        return _hook(obj)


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


def decode(frame: bytes, limits: Limits = OBSERVATION) -> Any:
    """One binary frame -> Python / numpy data; raises DecodeError on anything malformed or over
    ``limits``."""
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        raise DecodeError(f"expected a binary frame, got {type(frame).__name__}")
    budget = _Budget(limits.max_elements)
    try:
        return msgpack.unpackb(frame, object_hook=budget.object_hook,
                               list_hook=budget.list_hook, raw=False,
                               max_array_len=limits.max_array_len,
                               max_map_len=limits.max_map_len, max_str_len=limits.max_str_len,
                               max_ext_len=limits.max_ext_len, max_bin_len=len(frame))
    except DecodeError:
        raise
    except ValueError as e:
        msg = str(e)
        if "exceeds max_" in msg:  # msgpack's own limits: "1025 exceeds max_array_len(1024)"
            raise DecodeError(f"frame over a limit: {msg}") from None
        raise DecodeError(f"malformed msgpack frame: {type(e).__name__}: {e}") from None
    except Exception as e:  # ExtraData, StackError, UnicodeDecodeError, ...
        raise DecodeError(f"malformed msgpack frame: {type(e).__name__}: {e}") from None
