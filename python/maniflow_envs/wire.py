"""The openpi wire format: msgpack with numpy support.

Byte-compatible with ``openpi_client.msgpack_numpy`` (openpi-client 0.1.2):

* ``np.ndarray`` (including 0-d arrays) -> a 4-entry map whose keys are msgpack *bin*::

      {b"__ndarray__": True, b"data": <C-order bytes>, b"dtype": "<f4", b"shape": [..]}

* numpy scalars (``np.generic``) -> ``{b"__npgeneric__": True, b"data": <value>, b"dtype": "<f8"}``
  NOTE: ``np.float64`` subclasses Python ``float``, so msgpack packs it natively as a float64
  (no map) and it decodes as a plain ``float`` -- the same bytes openpi-client produces.
* object (``O``), void (``V``) and complex (``c``) dtypes are rejected.
* everything else is ordinary msgpack (``use_bin_type=True``: ``str`` -> str, ``bytes`` -> bin;
  Python floats travel as float64; tuples become lists on the way back).

Decoded arrays are read-only views of the received buffer (as in openpi-client); call
``np.array(a)`` for a writable copy.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

__all__ = ["pack", "unpack", "Packer", "WireError"]

_REJECTED_KINDS = ("V", "O", "c")


class WireError(ValueError):
    """Raised for values that cannot travel on the wire or malformed array maps."""


def _default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REJECTED_KINDS:
        raise WireError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {
            b"__ndarray__": True,
            b"data": obj.tobytes(),  # C order, also for non-contiguous views
            b"dtype": obj.dtype.str,
            b"shape": obj.shape,
        }
    if isinstance(obj, np.generic):
        return {
            b"__npgeneric__": True,
            b"data": obj.item(),
            b"dtype": obj.dtype.str,
        }
    raise TypeError(f"cannot serialize {type(obj).__name__} on the openpi wire")


def _checked_dtype(s: Any) -> np.dtype:
    if not isinstance(s, (str, bytes)):
        raise WireError(f"array dtype must be a string, got {type(s).__name__}")
    try:
        dt = np.dtype(s)
    except TypeError as e:
        raise WireError(f"bad dtype {s!r}: {e}") from None
    if dt.kind in _REJECTED_KINDS:
        raise WireError(f"Unsupported dtype: {dt}")
    return dt


def _object_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dt = _checked_dtype(obj.get(b"dtype"))
        shape = obj.get(b"shape")
        data = obj.get(b"data")
        if not isinstance(shape, (list, tuple)) or not all(
            isinstance(n, int) and n >= 0 for n in shape
        ):
            raise WireError(f"bad array shape {shape!r}")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise WireError("array data must be msgpack bin")
        expected = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        if len(data) != expected:
            raise WireError(
                f"array data has {len(data)} bytes, shape {list(shape)} of {dt.str} needs {expected}"
            )
        return np.ndarray(buffer=data, dtype=dt, shape=tuple(shape))
    if b"__npgeneric__" in obj:
        dt = _checked_dtype(obj.get(b"dtype"))
        return dt.type(obj.get(b"data"))
    return obj


def pack(obj: Any) -> bytes:
    """Serialize ``obj`` (maps, lists, scalars, numpy arrays/scalars) to openpi msgpack bytes."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Inverse of :func:`pack`; numpy array maps become (read-only) numpy arrays."""
    return msgpack.unpackb(data, object_hook=_object_hook, raw=False)


class Packer:
    """Reusable packer (same output as :func:`pack`)."""

    def __init__(self) -> None:
        self._p = msgpack.Packer(default=_default, use_bin_type=True)

    def pack(self, obj: Any) -> bytes:
        return self._p.pack(obj)
