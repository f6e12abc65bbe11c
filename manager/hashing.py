"""Backbone hash: one content digest per frozen backbone, whatever file layout it comes in.

An expert only fits the exact weights it was trained against, so experts name their
backbone by content, not by a model name that two different checkpoints can share.

The recipe (hex SHA-256)::

    for name in sorted(canonical tensor names):           # Python str order (code points)
        sha256.update(json.dumps([name, dtype, shape]).encode())   # e.g. '["encoder.0.weight", "bfloat16", [16, 32]]'
        sha256.update(raw little-endian bytes, C order)             # prod(shape) * itemsize bytes

``dtype`` is torch's name without the ``torch.`` prefix (``float32``, ``bfloat16``,
``int64``, ``bool``, ...) and ``shape`` a JSON list of ints (``[]`` for a scalar).
``json.dumps`` uses its default separators (``", "``). The record is unambiguous: the
JSON array closes itself and the byte count follows from dtype and shape. The same
recipe is the stand-in of ``sim_eval.compat``, so hashes recorded before this module
existed stay valid for plain (unwrapped) models.

What is hashed, so that a model object, its ``state_dict()``, one ``.safetensors`` file
or a sharded directory (with ``*.safetensors.index.json``) give the same digest:

* exactly the state dict's tensors: parameters and *persistent* buffers (the ones
  ``save_pretrained``/``safetensors`` write); non-persistent buffers never reach a file;
* tied (aliased) tensors once, under the name that sorts last: a module's state dict
  lists ``lm_head.weight`` and ``model.embed_tokens.weight`` for one tensor, while
  ``save_pretrained`` writes the embedding only (it sorts after ``lm_head``);
* wrappers removed, per key: PEFT's ``base_model.model.`` prefix, its ``.base_layer.``
  and ``.original_module.`` infixes, ``torch.compile``'s ``_orig_mod.`` prefix, and the
  ``module.`` prefix of DataParallel/DDP when *every* key carries it;
* derived index buffers excluded (last name component ``position_ids``, ``token_type_ids``,
  ``num_batches_tracked``, ``inv_freq``, ``masked_bias``): recomputed by the code, not
  learned, and written into files by some library versions only (all-MiniLM-L6-v2's
  ``model.safetensors`` has ``embeddings.position_ids``; the model transformers 5 builds
  from it does not);
* adapter tensors excluded: PEFT's ``lora_A``/``lora_B``/``lora_embedding_*``/
  ``lora_magnitude_vector`` entries and ``modules_to_save`` copies, so a PEFT-wrapped
  model hashes like its base model.

Streaming: a file is read tensor by tensor in 8 MiB chunks straight from disk (the header
gives each tensor's byte range), never materialized; a module's tensors are hashed one at a
time (a CUDA tensor is copied to the CPU alone), so memory stays at one tensor at most.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from manager.errors import ExpertValidationError, NotSafetensorsError, TensorSpecError, TruncatedFileError
from manager.format import LORA_A_SUFFIX, LORA_B_SUFFIX

if TYPE_CHECKING:  # pragma: no cover
    import torch

__all__ = ["backbone_hash", "canonical_name", "hash_records"]

_CHUNK = 8 * 1024 * 1024
_MAX_MODEL_HEADER = 256 * 1024 * 1024

#: safetensors dtype -> (torch dtype name, itemsize)
_ST_DTYPES: dict[str, tuple[str, int]] = {
    "F64": ("float64", 8),
    "F32": ("float32", 4),
    "F16": ("float16", 2),
    "BF16": ("bfloat16", 2),
    "F8_E4M3": ("float8_e4m3fn", 1),
    "F8_E5M2": ("float8_e5m2", 1),
    "I64": ("int64", 8),
    "I32": ("int32", 4),
    "I16": ("int16", 2),
    "I8": ("int8", 1),
    "U64": ("uint64", 8),
    "U32": ("uint32", 4),
    "U16": ("uint16", 2),
    "U8": ("uint8", 1),
    "BOOL": ("bool", 1),
    "C64": ("complex64", 8),
}

# Tensors PEFT adds beside the base weights (matched as a path component).
_ADAPTER_PARTS = (
    LORA_A_SUFFIX[1:],
    LORA_B_SUFFIX[1:],
    "lora_embedding_A",
    "lora_embedding_B",
    "lora_magnitude_vector",
    "modules_to_save",
    "lora_dropout",
)


#: Buffers recomputed from the config (not learned) that only some library versions save.
_DERIVED_BUFFERS = frozenset({"position_ids", "token_type_ids", "num_batches_tracked", "inv_freq", "masked_bias"})


def canonical_name(name: str) -> str | None:
    """The name a tensor is hashed under, or ``None`` if it is not hashed (see the module docstring)."""
    for prefix in ("_orig_mod.", "base_model.model."):
        if name.startswith(prefix):
            name = name[len(prefix) :]
    parts = name.split(".")
    if any(p in _ADAPTER_PARTS for p in parts) or parts[-1] in _DERIVED_BUFFERS:
        return None
    parts = [p for p in parts if p not in ("base_layer", "original_module", "_orig_mod")]
    return ".".join(parts)


def _canonical_map(names: list[str]) -> dict[str, str]:
    """original name -> canonical name, refusing two tensors that would hash under one name."""
    ddp = bool(names) and all(n.startswith("module.") for n in names)
    out: dict[str, str] = {}
    seen: dict[str, str] = {}
    for original in names:
        name = original[len("module.") :] if ddp else original
        canon = canonical_name(name)
        if canon is None:
            continue
        if canon in seen:
            raise ExpertValidationError(
                f"tensors {seen[canon]!r} and {original!r} both stand for {canon!r} once wrappers are removed",
                field=original,
                fix="Hash the unwrapped base model (model.get_base_model() for PEFT) or its saved files.",
            )
        seen[canon] = original
        out[original] = canon
    return out


def _record(name: str, dtype: str, shape: list[int]) -> bytes:
    return json.dumps([name, dtype, list(shape)]).encode()


def hash_records(records: Iterator[tuple[str, str, list[int], Iterator[bytes | memoryview]]]) -> str:
    """SHA-256 over ``(name, dtype, shape, chunks)`` records already in sorted name order."""
    h = hashlib.sha256()
    for name, dtype, shape, chunks in records:
        h.update(_record(name, dtype, shape))
        for chunk in chunks:
            h.update(chunk)
    return h.hexdigest()


# ============================================================================ tensors in memory
def _tensor_chunks(t: torch.Tensor) -> Iterator[memoryview]:
    import torch

    t = t.detach()
    if t.device.type != "cpu":
        t = t.to("cpu")
    t = t.contiguous()
    if t.numel() == 0:
        return
    flat = t.reshape(-1).view(torch.uint8) if t.dtype != torch.bool else t.reshape(-1).to(torch.uint8)
    step = _CHUNK
    for start in range(0, flat.numel(), step):
        yield memoryview(flat[start : start + step].numpy().data)


def _hash_state_dict(state: Mapping[str, Any]) -> str:
    import torch

    tensors = {k: v for k, v in state.items() if isinstance(v, torch.Tensor)}
    # Aliases (tied weights): keep the last name in sorted order, as save_pretrained does for HF models.
    by_storage: dict[tuple[Any, ...], str] = {}
    for name in sorted(tensors):
        t = tensors[name]
        if t.numel() == 0 or t.device.type == "meta":
            continue
        key = (t.device, t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape), tuple(t.stride()), t.dtype)
        by_storage[key] = name
    keep = set(by_storage.values()) | {n for n, t in tensors.items() if t.numel() == 0}
    for n, t in tensors.items():
        if t.device.type == "meta":
            raise ExpertValidationError(
                f"tensor {n!r} is on the meta device and has no values to hash",
                field=n,
                fix="Load the weights first (not with device_map='meta' / init_empty_weights).",
            )
    mapping = _canonical_map(sorted(keep))
    order = sorted(mapping, key=lambda n: mapping[n])

    def records() -> Iterator[tuple[str, str, list[int], Iterator[bytes | memoryview]]]:
        for original in order:
            t = tensors[original]
            yield mapping[original], str(t.dtype).removeprefix("torch."), list(t.shape), _tensor_chunks(t)

    return hash_records(records())


# ============================================================================ files
def _read_header(path: Path) -> tuple[int, dict[str, Any]]:
    """(data start, header) of a safetensors model file; only what hashing needs is checked."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        prefix = fh.read(8)
        if len(prefix) < 8:
            raise NotSafetensorsError(f"{path} is {size} bytes, too short to be safetensors", field=str(path))
        (n,) = struct.unpack("<Q", prefix)
        if n == 0 or n > _MAX_MODEL_HEADER or 8 + n > size:
            raise NotSafetensorsError(
                f"{path}: header length {n} does not fit the file ({size} bytes)", field=str(path)
            )
        try:
            header = json.loads(fh.read(n).decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            raise NotSafetensorsError(f"{path}: the header is not UTF-8 JSON", field=str(path)) from None
    if not isinstance(header, dict):
        raise NotSafetensorsError(f"{path}: the header is not a JSON object", field=str(path))
    header.pop("__metadata__", None)
    data_len = size - 8 - n
    for name, spec in header.items():
        if not isinstance(spec, dict) or spec.get("dtype") not in _ST_DTYPES:
            raise TensorSpecError(f"{path}: tensor {name!r} has an unknown dtype", field=name)
        start, end = spec["data_offsets"]
        itemsize = _ST_DTYPES[spec["dtype"]][1]
        numel = 1
        for d in spec["shape"]:
            numel *= int(d)
        if end - start != numel * itemsize or end > data_len or start < 0:
            raise TruncatedFileError(
                f"{path}: tensor {name!r} has offsets {spec['data_offsets']} that do not fit", field=name
            )
    return 8 + n, header


def _file_chunks(path: Path, start: int, length: int) -> Iterator[bytes]:
    with open(path, "rb") as fh:
        fh.seek(start)
        remaining = length
        while remaining:
            buf = fh.read(min(_CHUNK, remaining))
            if not buf:
                raise TruncatedFileError(f"{path} ends inside a tensor", field=str(path))
            remaining -= len(buf)
            yield buf


def model_files(path: str | os.PathLike[str]) -> list[Path]:
    """The safetensors files of a model: one file, an index's shards, ``model.safetensors``, or all in a folder."""
    p = Path(path)
    if p.is_file():
        if p.suffix in (".bin", ".pt", ".pth", ".ckpt"):
            raise NotSafetensorsError(
                f"{p} is a pickle checkpoint; CORAL never unpickles model files",
                field=str(p),
                fix="Convert it once with safetensors (`save_file(model.state_dict(), 'model.safetensors')`).",
            )
        if p.name.endswith(".index.json"):
            return _index_files(p)
        return [p]
    if not p.is_dir():
        raise FileNotFoundError(f"{p} is neither a file nor a directory")
    indexes = sorted(p.glob("*.safetensors.index.json"))
    if len(indexes) == 1:
        return _index_files(indexes[0])
    if len(indexes) > 1:
        raise NotSafetensorsError(
            f"{p} holds several indexes {[i.name for i in indexes]}",
            field=str(p),
            fix="Point at the index file of the model to hash.",
        )
    if (p / "model.safetensors").is_file():
        return [p / "model.safetensors"]
    files = sorted(f for f in p.glob("*.safetensors") if not f.name.startswith("adapter_model"))
    if not files:
        hint = " (it is a PEFT adapter, not a model)" if (p / "adapter_config.json").exists() else ""
        raise NotSafetensorsError(
            f"{p} holds no model .safetensors file{hint}", field=str(p), fix="Point at the base model's folder or file."
        )
    return files


def _index_files(index: Path) -> list[Path]:
    try:
        weight_map = json.loads(index.read_text())["weight_map"]
    except (OSError, ValueError, KeyError, TypeError):
        raise NotSafetensorsError(f"{index} is not a safetensors index (no 'weight_map')", field=str(index)) from None
    return [index.parent / f for f in sorted(set(weight_map.values()))]


def _hash_files(files: list[Path]) -> str:
    entries: dict[str, tuple[Path, int, dict[str, Any]]] = {}
    for f in files:
        data_start, header = _read_header(f)
        for name, spec in header.items():
            if name in entries:
                raise TensorSpecError(f"tensor {name!r} is in both {entries[name][0].name} and {f.name}", field=name)
            entries[name] = (f, data_start, spec)
    mapping = _canonical_map(sorted(entries))
    order = sorted(mapping, key=lambda n: mapping[n])

    def records() -> Iterator[tuple[str, str, list[int], Iterator[bytes | memoryview]]]:
        for original in order:
            f, data_start, spec = entries[original]
            s, e = spec["data_offsets"]
            yield (
                mapping[original],
                _ST_DTYPES[spec["dtype"]][0],
                [int(d) for d in spec["shape"]],
                _file_chunks(f, data_start + s, e - s),
            )

    return hash_records(records())


def backbone_hash(model_or_state_dict_or_path: Any) -> str:
    """Hex SHA-256 of a backbone: an ``nn.Module``, a state dict, a ``.safetensors`` file or a model folder."""
    obj = model_or_state_dict_or_path
    if isinstance(obj, (str, os.PathLike)):
        return _hash_files(model_files(obj))
    if hasattr(obj, "state_dict") and callable(obj.state_dict):
        return _hash_state_dict(obj.state_dict())
    if isinstance(obj, Mapping):
        return _hash_state_dict(obj)
    raise TypeError(f"backbone_hash takes a torch module, a state dict or a path, not {type(obj).__name__}")
