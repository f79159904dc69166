"""Arrays and accumulator dataclasses as bytes for Redis: raw little-endian data with a small header.

Never pickle: everything read back from Redis is parsed, validated (dtype from an allow-list, sizes
checked against the shape) and copied into a fresh numpy array, so a hostile or corrupt value can at
worst raise `CodecError`.

Packed format (one value holding several named arrays):
    b"TFA1" | uint32 LE header length | header (UTF-8 JSON) | array bytes, concatenated
    header = {"arrays": [{"name": str, "dtype": "<f8", "shape": [..]}, ...]}
"""
from __future__ import annotations

import dataclasses
import json
import math
import struct
from typing import Any, TypeVar

import numpy as np

MAGIC = b"TFA1"
# Only plain numeric little-endian dtypes travel; object or structured dtypes never do.
ALLOWED_DTYPES = {"<f8", "<f4", "<i8", "<i4", "<u8", "<u4", "|u1", "|b1"}
MAX_HEADER = 1 << 20  # bytes; a header is a few hundred bytes, anything larger is corrupt
MAX_NDIM = 4

T = TypeVar("T")


class CodecError(ValueError):
    """A stored value is not a valid packed array set."""


def _le_dtype(a: np.ndarray) -> np.dtype:
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    if dt.str not in ALLOWED_DTYPES:
        raise CodecError(f"dtype {a.dtype} cannot be encoded")
    return dt


def pack_arrays(arrays: dict[str, np.ndarray]) -> bytes:
    """Named arrays -> one bytes value (C order, little-endian)."""
    entries, chunks = [], []
    for name, a in arrays.items():
        a = np.asarray(a)
        dt = _le_dtype(a)
        entries.append({"name": name, "dtype": dt.str, "shape": list(a.shape)})
        chunks.append(np.ascontiguousarray(a, dtype=dt).tobytes())
    header = json.dumps({"arrays": entries}, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<I", len(header)) + header + b"".join(chunks)


def unpack_arrays(data: bytes) -> dict[str, np.ndarray]:
    """Inverse of pack_arrays; raises CodecError on anything malformed."""
    if not isinstance(data, (bytes, bytearray, memoryview)) or data[:4] != MAGIC or len(data) < 8:
        raise CodecError("not a packed array value")
    (hlen,) = struct.unpack_from("<I", data, 4)
    if hlen > MAX_HEADER or 8 + hlen > len(data):
        raise CodecError("bad header length")
    try:
        header = json.loads(bytes(data[8:8 + hlen]))
        entries = header["arrays"]
    except (ValueError, KeyError, TypeError) as exc:
        raise CodecError(f"bad header: {exc}") from None
    out: dict[str, np.ndarray] = {}
    pos = 8 + hlen
    for e in entries:
        try:
            name, dts, shape = str(e["name"]), str(e["dtype"]), tuple(int(s) for s in e["shape"])
        except (KeyError, TypeError, ValueError):
            raise CodecError("bad array entry") from None
        if dts not in ALLOWED_DTYPES or len(shape) > MAX_NDIM or any(s < 0 for s in shape):
            raise CodecError(f"array {name!r}: bad dtype or shape")
        dt = np.dtype(dts)
        nbytes = math.prod(shape) * dt.itemsize  # exact ints (np.prod was a third of a task spec's decode)
        if pos + nbytes > len(data):
            raise CodecError(f"array {name!r}: truncated")
        out[name] = np.frombuffer(data, dt, count=nbytes // dt.itemsize, offset=pos).reshape(shape).copy()
        pos += nbytes
    if pos != len(data):
        raise CodecError("trailing bytes")
    return out


def dataclass_arrays(obj: Any, prefix: str) -> dict[str, np.ndarray]:
    """Array fields of an accumulator dataclass (SampleSums, PilotSums, ...) as "prefix.field"."""
    return {f"{prefix}.{f.name}": getattr(obj, f.name) for f in dataclasses.fields(obj)}


def dataclass_from_arrays(cls: type[T], arrays: dict[str, np.ndarray], prefix: str) -> T | None:
    """Rebuild `cls` from the "prefix.field" entries; None if none are present (e.g. no pilot)."""
    names = [f.name for f in dataclasses.fields(cls)]
    present = [n for n in names if f"{prefix}.{n}" in arrays]
    if not present:
        return None
    if len(present) != len(names):
        missing = sorted(set(names) - set(present))
        raise CodecError(f"{prefix}: missing fields {missing}")
    return cls(**{n: arrays[f"{prefix}.{n}"] for n in names})


def to_hash(obj: Any, prefix: str) -> dict[str, bytes]:
    """Dataclass -> Redis hash mapping, one field per array (each field a packed single array)."""
    return {k: pack_arrays({k: v}) for k, v in dataclass_arrays(obj, prefix).items()}


def from_hash(cls: type[T], mapping: dict[bytes | str, bytes], prefix: str) -> T | None:
    """Inverse of to_hash (mapping as returned by HGETALL, field names bytes or str)."""
    arrays: dict[str, np.ndarray] = {}
    for k, v in mapping.items():
        key = k.decode() if isinstance(k, bytes) else k
        if key.startswith(prefix + "."):
            arrays.update(unpack_arrays(v))
    return dataclass_from_arrays(cls, arrays, prefix)
