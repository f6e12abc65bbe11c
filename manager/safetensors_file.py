"""The safetensors container: header parsing, byte-layout checks, the NaN/Inf scan, serialization.

Numpy and the standard library only. Knows nothing of CORAL's tensor names or metadata
keys (that is :mod:`manager.format`); it enforces the container rules every expert file
obeys first: a bounded header that lies inside the file and is a JSON object whose
metadata maps strings to strings; per tensor a known dtype, a shape of non-negative ints
and offsets that span exactly ``prod(shape) * itemsize`` bytes; tensors that neither
overlap nor leave holes and end exactly at the end of the file.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import IO, Any, BinaryIO

import numpy as np

from manager.errors import (
    HeaderLengthError,
    HeaderTooLargeError,
    MetadataError,
    NonFiniteError,
    NotSafetensorsError,
    OverlappingTensorsError,
    TensorSpecError,
    TruncatedFileError,
)

__all__ = [
    "DEFAULT_MAX_HEADER_BYTES",
    "DTYPES",
    "DTYPE_NAMES",
    "MAX_NDIM",
    "MAX_TENSORS",
    "RawTensor",
    "SafetensorsHeader",
    "TensorInfo",
    "check_finite",
    "dtype_of",
    "parse_header",
    "serialize",
]

#: Bound on the JSON header: an expert for a 0.8B model has a few hundred tensors (~50 KB).
DEFAULT_MAX_HEADER_BYTES = 8 * 1024 * 1024
MAX_TENSORS = 100_000
MAX_NDIM = 8

#: safetensors dtype -> (itemsize in bytes, numpy view dtype for bit checks, kind)
DTYPES: dict[str, tuple[int, str, str]] = {
    "F64": (8, "<u8", "float"),
    "F32": (4, "<u4", "float"),
    "F16": (2, "<u2", "float"),
    "BF16": (2, "<u2", "float"),
    "F8_E4M3": (1, "u1", "float"),
    "F8_E5M2": (1, "u1", "float"),
    "I64": (8, "<i8", "int"),
    "I32": (4, "<i4", "int"),
    "I16": (2, "<i2", "int"),
    "I8": (1, "i1", "int"),
    "U64": (8, "<u8", "int"),
    "U32": (4, "<u4", "int"),
    "U16": (2, "<u2", "int"),
    "U8": (1, "u1", "int"),
    "BOOL": (1, "u1", "int"),
}

#: Exponent-all-ones mask per float dtype: a value is NaN or Inf iff (bits & mask) == mask.
_NONFINITE_MASK: dict[str, int] = {
    "F64": 0x7FF0000000000000,
    "F32": 0x7F800000,
    "F16": 0x7C00,
    "BF16": 0x7F80,
    "F8_E4M3": 0x7F,  # e4m3fn has no Inf; NaN is S.1111.111
    "F8_E5M2": 0x7C,
}

#: safetensors dtype <-> the names torch and our metadata use.
DTYPE_NAMES = {
    "F64": "float64",
    "F32": "float32",
    "F16": "float16",
    "BF16": "bfloat16",
    "F8_E4M3": "float8_e4m3fn",
    "F8_E5M2": "float8_e5m2",
}
_NUMPY_TO_DTYPE = {
    "float64": "F64",
    "float32": "F32",
    "float16": "F16",
    "int64": "I64",
    "int32": "I32",
    "int16": "I16",
    "int8": "I8",
    "uint64": "U64",
    "uint32": "U32",
    "uint16": "U16",
    "uint8": "U8",
    "bool": "BOOL",
}

_TENSOR_NAME_RE = re.compile(r"^[A-Za-z0-9_\-]+(\.[A-Za-z0-9_\-]+)*$")
_FINITE_CHUNK_BYTES = 8 * 1024 * 1024


# ============================================================================ header
@dataclass(frozen=True)
class TensorInfo:
    """One tensor's entry in the header; offsets are relative to the data section."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    start: int
    end: int

    @property
    def nbytes(self) -> int:
        return self.end - self.start

    @property
    def numel(self) -> int:
        return math.prod(self.shape)


@dataclass(frozen=True)
class SafetensorsHeader:
    tensors: dict[str, TensorInfo]
    metadata: dict[str, str]
    header_len: int
    file_size: int

    @property
    def data_start(self) -> int:
        return 8 + self.header_len


def _source_size(fh: IO[bytes]) -> int:
    pos = fh.tell()
    fh.seek(0, os.SEEK_END)
    size = fh.tell()
    fh.seek(pos)
    return size


def parse_header(
    source: str | os.PathLike[str] | BinaryIO | bytes,
    *,
    max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
) -> SafetensorsHeader:
    """Read and structurally check a safetensors header without reading tensor data."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        return parse_header(io.BytesIO(bytes(source)), max_header_bytes=max_header_bytes)
    if isinstance(source, (str, os.PathLike)):
        with open(source, "rb") as stream:
            return parse_header(stream, max_header_bytes=max_header_bytes)
    fh: IO[bytes] = source
    file_size = _source_size(fh)
    header_len = _read_header_length(fh, file_size, max_header_bytes)
    header = _read_header_object(fh, header_len)
    metadata = _header_metadata(header)
    if len(header) > MAX_TENSORS:
        raise TensorSpecError(f"{len(header)} tensors is more than the {MAX_TENSORS} allowed", field="file")

    data_len = file_size - 8 - header_len
    tensors: dict[str, TensorInfo] = {}
    for name, spec in header.items():
        tensors[name] = _tensor_info(name, spec, data_len)
    _check_layout(tensors, data_len)
    return SafetensorsHeader(tensors=tensors, metadata=metadata, header_len=header_len, file_size=file_size)


def _read_header_length(fh: IO[bytes], file_size: int, max_header_bytes: int) -> int:
    """The u64 in front of the header, refused before anything that large is read."""
    fh.seek(0)
    prefix = fh.read(8)
    if len(prefix) < 8:
        raise NotSafetensorsError(
            f"file is {file_size} bytes, too short to be safetensors (needs an 8-byte header length)",
            field="file",
        )
    (header_len,) = struct.unpack("<Q", prefix)
    if header_len == 0:
        raise NotSafetensorsError("the header length is 0: this is not a safetensors file", field="file")
    if 8 + header_len > file_size:
        raise HeaderLengthError(
            f"the first 8 bytes give a header length of {header_len}, larger than the rest of the file "
            f"({file_size - 8} bytes): this is not a safetensors file, or it was cut short",
            field="file",
        )
    if header_len > max_header_bytes:
        raise HeaderTooLargeError(
            f"header length {header_len} is over the limit of {max_header_bytes} bytes",
            field="file",
            fix="An expert's header is a few KB; write the file with safetensors, not by hand.",
        )
    return int(header_len)


def _read_header_object(fh: IO[bytes], header_len: int) -> dict[str, Any]:
    raw = fh.read(header_len)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise NotSafetensorsError(
            f"the header is not valid UTF-8 JSON ({exc.__class__.__name__}: {exc})", field="file"
        ) from None
    if not isinstance(header, dict):
        raise NotSafetensorsError(f"the header is a JSON {type(header).__name__}, not an object", field="file")
    return header


def _header_metadata(header: dict[str, Any]) -> dict[str, str]:
    """Take ``__metadata__`` out of the header: what is left are the tensor entries."""
    metadata_raw = header.pop("__metadata__", None) or {}
    if not isinstance(metadata_raw, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in metadata_raw.items()
    ):
        raise MetadataError("header '__metadata__' must map strings to strings", field="__metadata__")
    return dict(metadata_raw)


def _tensor_info(name: str, spec: Any, data_len: int) -> TensorInfo:
    if not _TENSOR_NAME_RE.match(name) or len(name) > 1000:
        raise TensorSpecError(
            f"tensor name {name[:200]!r} is not a dotted module path",
            field=name[:200],
            fix="Name tensors '<module path>.lora_A', '<module path>.lora_B' or '<module path>.<param>'.",
        )
    if not isinstance(spec, dict):
        raise TensorSpecError(f"tensor {name!r}: entry must be an object", field=name)
    dtype, shape, offsets = spec.get("dtype"), spec.get("shape"), spec.get("data_offsets")
    if dtype not in DTYPES:
        raise TensorSpecError(
            f"tensor {name!r}: unknown dtype {dtype!r}", field=name, fix=f"Use one of {sorted(DTYPES)}."
        )
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_NDIM
        or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d < 2**40 for d in shape)
    ):
        raise TensorSpecError(
            f"tensor {name!r}: shape {shape!r} must be a list of at most {MAX_NDIM} non-negative ints", field=name
        )
    if (
        not isinstance(offsets, list)
        or len(offsets) != 2
        or not all(isinstance(o, int) and not isinstance(o, bool) and o >= 0 for o in offsets)
        or offsets[0] > offsets[1]
    ):
        raise TensorSpecError(
            f"tensor {name!r}: data_offsets {offsets!r} must be [start, end] with 0 <= start <= end", field=name
        )
    start, end = offsets
    expected = math.prod(shape) * DTYPES[dtype][0]
    if end - start != expected:
        raise TensorSpecError(
            f"tensor {name!r}: {dtype}{shape} needs {expected} bytes but its offsets span {end - start}",
            field=name,
        )
    if end > data_len:
        raise TruncatedFileError(
            f"tensor {name!r} ends at byte {end} of the data section, which has only {data_len} bytes",
            field=name,
        )
    return TensorInfo(name=name, dtype=dtype, shape=tuple(shape), start=start, end=end)


def _check_layout(tensors: Mapping[str, TensorInfo], data_len: int) -> None:
    cursor = 0
    previous: TensorInfo | None = None
    for info in sorted(tensors.values(), key=lambda t: (t.start, t.end)):
        if info.start < cursor:
            assert previous is not None
            raise OverlappingTensorsError(
                f"tensors {previous.name!r} [{previous.start}, {previous.end}) and {info.name!r} "
                f"[{info.start}, {info.end}) overlap",
                field=info.name,
                fix="Each tensor needs its own bytes; re-save the file with safetensors.",
            )
        if info.start > cursor:
            raise TensorSpecError(
                f"a hole of {info.start - cursor} bytes lies before tensor {info.name!r}", field=info.name
            )
        cursor = info.end
        previous = info
    if cursor != data_len:
        raise TensorSpecError(
            f"the data section has {data_len} bytes but the tensors cover {cursor}: trailing bytes",
            field="file",
        )


# ============================================================================ finiteness
def check_finite(
    path: str | os.PathLike[str], header: SafetensorsHeader, *, chunk_bytes: int = _FINITE_CHUNK_BYTES
) -> None:
    """Scan every float tensor for NaN/Inf by exponent bits, in bounded memory."""
    with open(path, "rb") as fh:
        for info in sorted(header.tensors.values(), key=lambda t: t.start):
            mask = _NONFINITE_MASK.get(info.dtype)
            if mask is None or info.nbytes == 0:
                continue
            itemsize, view, _ = DTYPES[info.dtype]
            step = max(itemsize, chunk_bytes - chunk_bytes % itemsize)
            fh.seek(header.data_start + info.start)
            remaining = info.nbytes
            index = 0
            while remaining:
                buf = fh.read(min(step, remaining))
                if not buf:
                    raise TruncatedFileError(f"tensor {info.name!r} is cut short", field=info.name)
                bits = np.frombuffer(buf, dtype=view)
                bad = np.flatnonzero((bits & mask) == mask)
                if bad.size:
                    raise NonFiniteError(
                        f"tensor {info.name!r} holds NaN or Inf (first at flat index {index + int(bad[0])})",
                        field=info.name,
                    )
                remaining -= len(buf)
                index += bits.size


# ============================================================================ writing (numpy)
@dataclass(frozen=True)
class RawTensor:
    """Tensor bytes in a dtype numpy lacks (BF16, F8): little-endian, C order."""

    dtype: str
    shape: tuple[int, ...]
    data: bytes


def dtype_of(array: np.ndarray | RawTensor) -> str:
    if isinstance(array, RawTensor):
        return array.dtype
    try:
        return _NUMPY_TO_DTYPE[array.dtype.name]
    except KeyError:
        raise TensorSpecError(f"numpy dtype {array.dtype} has no safetensors equivalent", field="dtype") from None


def serialize(tensors: Mapping[str, np.ndarray | RawTensor], metadata: Mapping[str, str] | None = None) -> bytes:
    """Bytes of a safetensors file (tensors laid out in name order, header 8-byte aligned)."""
    header: dict[str, Any] = {}
    if metadata:
        header["__metadata__"] = dict(metadata)
    chunks: list[bytes] = []
    offset = 0
    for name in sorted(tensors):
        t = tensors[name]
        if isinstance(t, RawTensor):
            data, shape = t.data, list(t.shape)
        else:
            arr = np.ascontiguousarray(t)
            data, shape = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes(), list(arr.shape)
        header[name] = {"dtype": dtype_of(t), "shape": shape, "data_offsets": [offset, offset + len(data)]}
        chunks.append(data)
        offset += len(data)
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    return struct.pack("<Q", len(raw)) + raw + b"".join(chunks)
