"""The wire format: msgpack messages with numpy arrays, as openpi's ``msgpack_numpy`` writes them.

Arrays are decoded from openpi's ``{"__ndarray__": True, ...}`` dicts, msgpack ext type
:data:`NDARRAY_EXT` and ``msgpack-numpy``'s ``{"nd": True, ...}``; a message that does not decode
is an error naming what is wrong with its bytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from manager.errors import ConfigError, CoralError, PolicyServerError

PROTOCOL = "openpi-websocket-msgpack/1"
NDARRAY_EXT = 42  # our ext type code for arrays (decoded; we encode openpi's dict form)


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "OVU":  # object/void/unicode arrays have no portable byte layout
            raise ConfigError(
                f"cannot send an array of dtype {obj.dtype}", field="observation", fix="Send numeric or bool arrays."
            )
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot msgpack {type(obj).__name__}")


@dataclass(frozen=True)
class _Malformed:
    """An array layout that does not decode; kept in place so the error can name the key it sits under."""

    why: str


def _array(dtype: Any, shape: Any, data: Any) -> np.ndarray | _Malformed:
    try:
        dt = np.dtype(dtype.decode() if isinstance(dtype, bytes) else dtype)
    except (TypeError, ValueError, UnicodeDecodeError):
        return _Malformed(f"its dtype {dtype!r} is not a numpy dtype")
    if dt.kind in "OV":  # object arrays cannot come from bytes without pickle; void has no meaning here
        return _Malformed(f"its dtype {dt.str} (object/void) is refused")
    if not isinstance(shape, list | tuple) or not all(
        isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape
    ):
        return _Malformed(f"its shape {shape!r} is not a list of non-negative ints")
    if not isinstance(data, bytes):
        return _Malformed(f"its data is {type(data).__name__}, not bytes")
    need = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if len(data) != need:
        return _Malformed(f"its data holds {len(data)} bytes, but dtype {dt.str} and shape {list(shape)} need {need}")
    return np.frombuffer(data, dtype=dt).reshape([int(s) for s in shape]).copy()


def _decode_map(obj: dict[Any, Any]) -> Any:
    def get(key: str) -> Any:
        return obj[key] if key in obj else obj.get(key.encode())

    if get("__ndarray__"):
        return _array(get("dtype"), get("shape"), get("data"))
    if get("__npgeneric__"):
        try:
            return np.dtype(_str(get("dtype"))).type(get("data"))
        except (TypeError, ValueError, UnicodeDecodeError):
            return _Malformed(f"a numpy scalar of dtype {get('dtype')!r} with data {get('data')!r} does not decode")
    if get("nd") is True and get("type") is not None:  # msgpack-numpy's layout
        return _array(get("type"), get("shape"), get("data"))
    return {(_str(k) if isinstance(k, bytes) else k): v for k, v in obj.items()}


def _str(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _ext_hook(code: int, data: bytes) -> Any:
    if code == NDARRAY_EXT:
        try:
            dtype, shape, raw = msgpack.unpackb(data, raw=False)
        except (ValueError, TypeError, msgpack.UnpackException):
            return _Malformed(f"its ext type {NDARRAY_EXT} payload is not msgpack [dtype, shape, data]")
        return _array(dtype, shape, raw)
    return msgpack.ExtType(code, data)


def packb(obj: Any) -> bytes:
    """msgpack with numpy arrays in openpi's layout."""
    return bytes(msgpack.packb(obj, default=_encode, use_bin_type=True))


def pack_ext(arr: np.ndarray) -> msgpack.ExtType:
    """An array as our ext type (for clients that prefer ext over the dict layout)."""
    a = np.ascontiguousarray(arr)
    return msgpack.ExtType(NDARRAY_EXT, msgpack.packb([a.dtype.str, list(a.shape), a.tobytes()], use_bin_type=True))


def _not_msgpack(data: bytes, exc: Exception) -> str:
    """Why msgpack refused ``data``, in words (several of its exceptions carry no text)."""
    head = data[:16].hex(" ") + (" ..." if len(data) > 16 else "")
    if not data:
        return "the message is empty"
    if isinstance(exc, msgpack.ExtraData):
        why = (
            f"{plural(len(exc.extra), 'byte')} {'follows' if len(exc.extra) == 1 else 'follow'} the first msgpack value"
        )
    elif isinstance(exc, msgpack.FormatError):
        why = "it holds a byte that starts no msgpack value"
    elif isinstance(exc, msgpack.StackError):
        why = "it nests deeper than the decoder allows"
    elif "incomplete" in str(exc):
        why = "it ends inside a msgpack value (truncated)"
    elif isinstance(exc, TypeError):
        why = f"a map key is itself an array or a map ({exc})"
    else:
        why = f"{exc.__class__.__name__}: {exc}" if str(exc) else exc.__class__.__name__
    return f"the message ({len(data)} bytes: {head}) does not decode as msgpack: {why}"


def _first_malformed(obj: Any, path: tuple[Any, ...] = ()) -> tuple[tuple[Any, ...], str] | None:
    if isinstance(obj, _Malformed):
        return path, obj.why
    items: Any = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for key, value in items:
        found = _first_malformed(value, (*path, key))
        if found is not None:
            return found
    return None


def unpackb(data: bytes, *, error: type[CoralError] = PolicyServerError) -> Any:
    """Inverse of :func:`packb`; also decodes ext-type and msgpack-numpy arrays.

    Raises ``error`` (the server passes :class:`ObservationError`) naming what does not decode:
    the bytes, or the key of an array whose layout is inconsistent.
    """
    try:
        out = msgpack.unpackb(data, object_hook=_decode_map, ext_hook=_ext_hook, raw=False, strict_map_key=False)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise error(
            _not_msgpack(data, exc),
            field="message",
            fix="Send msgpack-encoded dicts (openpi_client.msgpack_numpy.packb).",
        ) from exc
    bad = _first_malformed(out)
    if bad is not None:
        keys, why = bad
        inner = "".join(f"[{k!r}]" for k in keys[1:])
        where, field = (f"{keys[0]!r}{inner}", f"{keys[0]}{inner}") if keys else ("the message", "message")
        raise error(
            f"{where} is not a valid array: {why}",
            field=field,
            fix="Encode arrays with openpi_client.msgpack_numpy.packb (or sim_eval.policy_server.packb).",
        )
    return out


def describe(value: Any) -> str:
    """What a decoded msgpack value is, in the words an error message uses."""
    if value is None:
        return "nil"
    if isinstance(value, np.ndarray):
        return f"a {value.dtype} array of shape {list(value.shape)}"
    if isinstance(value, np.generic):
        return f"a numpy {value.dtype} scalar"
    if isinstance(value, bytes):
        return f"bytes ({plural(len(value), 'byte')})"
    if isinstance(value, dict):
        return f"a map of {plural(len(value), 'key')}"
    if isinstance(value, list):
        return f"a list of {plural(len(value), 'item')}"
    names = {bool: "a bool", str: "a str", int: "an int", float: "a float", msgpack.ExtType: "a msgpack ext value"}
    return names.get(type(value), f"a {type(value).__name__}")


def plural(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"
