"""PEFT LoRA adapters <-> CORAL experts.

A PEFT adapter folder holds ``adapter_config.json`` and ``adapter_model.safetensors``
with keys ``base_model.model.<path>.lora_A.weight`` / ``.lora_B.weight`` and, for
``modules_to_save``, the saved module's parameters: ``base_model.model.<path>.<param>``
(what PEFT >= 0.12 writes) or ``...<path>.modules_to_save.<adapter>.<param>`` (the
in-memory form, which older exports contain). ``adapter_model.bin`` is a pickle and is
never loaded. Whole training libraries (one adapter folder per task) are
:mod:`manager.library`'s.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from manager.errors import MetadataError, NotSafetensorsError, TensorSpecError, UnpairedLoraError, UnsupportedLayerError
from manager.expert import Expert
from manager.format import LORA_A_SUFFIX, LORA_B_SUFFIX, ExpertMetadata, target_matches
from manager.fs import atomic_write

__all__ = ["CONFIG_NAME", "WEIGHTS_NAME", "export_peft", "import_peft"]

CONFIG_NAME = "adapter_config.json"
WEIGHTS_NAME = "adapter_model.safetensors"
PICKLE_WEIGHTS_NAME = "adapter_model.bin"
PEFT_PREFIX = "base_model.model."

_A = LORA_A_SUFFIX[1:]  # "lora_A": PEFT's module name for the factor
_B = LORA_B_SUFFIX[1:]


def _read_config(adapter_dir: Path) -> dict[str, Any]:
    cfg_path = adapter_dir / CONFIG_NAME
    if not cfg_path.is_file():
        raise MetadataError(
            f"{adapter_dir} has no {CONFIG_NAME}: not a PEFT adapter folder",
            field=CONFIG_NAME,
            fix="Point at the folder PEFT's save_pretrained wrote (adapter_config.json + adapter_model.safetensors).",
        )
    try:
        cfg = json.loads(cfg_path.read_text())
    except (OSError, ValueError) as exc:
        raise MetadataError(f"{cfg_path} is not JSON: {exc}", field=CONFIG_NAME) from None
    if not isinstance(cfg, dict):
        raise MetadataError(f"{cfg_path} must hold a JSON object", field=CONFIG_NAME)
    return cfg


def _check_config(cfg: Mapping[str, Any], where: Path) -> tuple[int, float, bool]:
    """(r, alpha, rslora) of a plain LoRA config; anything our format cannot express is refused."""
    peft_type = str(cfg.get("peft_type", "LORA")).upper()
    if peft_type != "LORA":
        raise MetadataError(
            f"{where}: peft_type {peft_type!r} is not LORA",
            field="peft_type",
            fix="Only LoRA adapters can become CORAL experts.",
        )
    try:
        r = int(cfg["r"])
        alpha = float(cfg.get("lora_alpha", r))
    except (KeyError, TypeError, ValueError):
        raise MetadataError(f"{where}: 'r' and 'lora_alpha' must be numbers", field="r") from None
    for key, default in (
        ("use_dora", False),
        ("lora_bias", False),
        ("target_parameters", None),
        ("layer_replication", None),
    ):
        if cfg.get(key) not in (default, None, False, [], {}):
            raise MetadataError(
                f"{where}: {key}={cfg[key]!r} is not supported by the CORAL format",
                field=key,
                fix="Train a plain LoRA adapter (no DoRA, no LoRA bias, no parameter targets).",
            )
    if cfg.get("bias", "none") not in ("none", None):
        raise MetadataError(
            f"{where}: bias={cfg['bias']!r} trains base biases, which a CORAL expert cannot carry",
            field="bias",
            fix="Use bias='none', or list the modules in modules_to_save.",
        )
    for key, base in (("rank_pattern", r), ("alpha_pattern", alpha)):
        pattern = cfg.get(key) or {}
        odd = {k: v for k, v in pattern.items() if float(v) != float(base)}
        if odd:
            raise MetadataError(
                f"{where}: {key} gives some modules another {'rank' if key == 'rank_pattern' else 'alpha'} ({odd}); "
                f"a CORAL expert has one rank and one alpha",
                field=key,
                fix="Retrain with a uniform r and lora_alpha, or split the adapter into one expert per setting.",
            )
    return r, alpha, bool(cfg.get("use_rslora", False))


def _saved_owner(path: str, modules_to_save: Iterable[str]) -> tuple[str, str] | None:
    """(module path, parameter name) of a saved-module tensor key, by PEFT's suffix rule.

    The outermost module a ``modules_to_save`` entry names owns the tensor; the in-memory
    form's ``modules_to_save.<adapter>.`` infix is dropped from the parameter name.
    """
    parts = path.split(".")
    best: tuple[int, str, str] | None = None
    for entry in modules_to_save:
        eparts = entry.split(".")
        n = len(eparts)
        for start in range(len(parts) - n):
            if parts[start : start + n] == eparts:
                rest = parts[start + n :]
                if len(rest) >= 3 and rest[0] == "modules_to_save":
                    rest = rest[2:]
                if best is None or start < best[0]:
                    best = (start, ".".join(parts[: start + n]), ".".join(rest))
                break
    return None if best is None else (best[1], best[2])


def import_peft(
    adapter_dir: str | os.PathLike[str],
    *,
    task_instruction: str | None = None,
    backbone_hash: str | None = None,
    name: str | None = None,
    tags: Iterable[str] = (),
) -> Expert:
    """Read a PEFT LoRA adapter folder into an :class:`Expert` (no pickle is ever loaded)."""
    d = Path(adapter_dir)
    cfg = _read_config(d)
    r, alpha, rslora = _check_config(cfg, d)
    weights = _weights_file(d)
    from safetensors.torch import load_file

    a_t, b_t, full = _sort_tensors(d, load_file(str(weights)), tuple(cfg.get("modules_to_save") or ()))
    lora = _pair_factors(d, a_t, b_t)
    from manager.merge.plan import check_mergeable

    check_mergeable(str(d), lora, full)  # what activate would refuse in the adapter itself, refused here
    meta = ExpertMetadata(
        task_instruction=task_instruction,
        backbone_hash=backbone_hash,
        rank=r,
        alpha=alpha,
        scaling="rslora" if rslora else "standard",
        target_modules=_target_names(cfg.get("target_modules"), lora),
        modules_to_save=tuple(sorted(full)),
        name=name,
        tags=tuple(tags),
    )
    meta = ExpertMetadata.from_mapping(meta.to_header(), source=str(d))  # the same checks as a file header
    return Expert(metadata=replace(meta, tags=tuple(tags)), lora=lora, full=full, source=d.resolve())


def _weights_file(d: Path) -> Path:
    weights = d / WEIGHTS_NAME
    if weights.is_file():
        return weights
    if (d / PICKLE_WEIGHTS_NAME).is_file():
        raise NotSafetensorsError(
            f"{d} holds {PICKLE_WEIGHTS_NAME}, a pickle; CORAL never unpickles files",
            field=PICKLE_WEIGHTS_NAME,
            fix="Re-save the adapter with safetensors: model.save_pretrained(dir, safe_serialization=True).",
        )
    raise NotSafetensorsError(f"{d} has no {WEIGHTS_NAME}", field=WEIGHTS_NAME)


_Factors = dict[str, torch.Tensor]  # module path -> one LoRA factor


def _sort_tensors(
    d: Path, raw: Mapping[str, torch.Tensor], saved_names: tuple[str, ...]
) -> tuple[_Factors, _Factors, dict[str, dict[str, torch.Tensor]]]:
    """(A factors, B factors, saved modules' parameters) of an adapter's tensors, by module path."""
    a_t: _Factors = {}
    b_t: _Factors = {}
    full: dict[str, dict[str, torch.Tensor]] = {}
    for key, tensor in raw.items():
        path = key[len(PEFT_PREFIX) :] if key.startswith(PEFT_PREFIX) else key
        factor = _lora_factor(d, key, path)
        if factor is not None:
            module, which = factor
            (a_t if which == _A else b_t)[module] = tensor
            continue
        owner = _saved_owner(path, saved_names)
        if owner is None:
            raise MetadataError(
                f"{d}: tensor {key!r} is neither a LoRA factor nor part of modules_to_save {list(saved_names)}",
                field=key,
            )
        module, param = owner
        full.setdefault(module, {})[param] = tensor
    return a_t, b_t, full


def _lora_factor(d: Path, key: str, path: str) -> tuple[str, str] | None:
    """(module path, "lora_A" or "lora_B") of a LoRA factor's key; None for any other tensor."""
    parts = path.split(".")
    if "lora_embedding_A" in parts or "lora_embedding_B" in parts:
        raise UnsupportedLayerError(
            f"{d}: {key!r} adapts an embedding; CORAL merges Linear and Conv1D layers only", field=key
        )
    factor = next((i for i, p in enumerate(parts) if p in (_A, _B)), None)
    if factor is None:
        return None
    # PEFT's lora.MultiheadAttention wraps its out_proj: "<mha>.base_layer.out_proj" is "<mha>.out_proj"
    module = ".".join(p for p in parts[:factor] if p != "base_layer")
    tail = parts[factor + 1 :]
    if tail and tail[0] not in ("weight",):  # ...lora_A.<adapter>.weight (in-memory form)
        tail = tail[1:]
    if tail != ["weight"]:
        raise TensorSpecError(
            f"{d}: unexpected LoRA tensor {key!r}",
            field=key,
            fix="Only lora_A.weight and lora_B.weight are expected (no lora bias).",
        )
    return module, parts[factor]


def _pair_factors(d: Path, a_t: _Factors, b_t: _Factors) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """``{module: (A, B)}`` in module order, every factor in one dtype."""
    for module in sorted(set(a_t) ^ set(b_t)):
        have, missing = (_A, _B) if module in a_t else (_B, _A)
        raise UnpairedLoraError(f"{d}: module {module!r} has {have} but no {missing}", field=f"{module}.{missing}")
    if not a_t:
        raise UnpairedLoraError(f"{d}: the adapter holds no LoRA factors", field=WEIGHTS_NAME)
    # One dtype for all factors: upcast (exact) when A and B were saved in different precisions.
    dtypes = {t.dtype for t in (*a_t.values(), *b_t.values())}
    common = dtypes.pop() if len(dtypes) == 1 else torch.float32
    return {m: (a_t[m].to(common).contiguous(), b_t[m].to(common).contiguous()) for m in sorted(a_t)}


def _target_names(targets_cfg: Any, lora: Mapping[str, object]) -> tuple[str, ...]:
    """The expert's target_modules: the config's names where they describe the modules present, else leaf names."""
    leafs = sorted({m.rsplit(".", 1)[-1] for m in lora})
    if isinstance(targets_cfg, list) and all(isinstance(t, str) for t in targets_cfg):
        # Keep the config's names where they describe the modules present (PEFT's suffix rule).
        used = sorted(t for t in targets_cfg if any(target_matches(m, t) for m in lora))
        targets = used if all(any(target_matches(m, t) for t in used) for m in lora) else leafs
    else:
        targets = leafs  # a regex (str) or "all-linear": name the modules found instead
    return tuple(targets)


def export_peft(
    expert: Expert,
    out_dir: str | os.PathLike[str],
    *,
    base_model_name_or_path: str | None = None,
    fan_in_fan_out: bool = False,
) -> Path:
    """Write ``expert`` as a PEFT adapter folder that ``PeftModel.from_pretrained`` loads.

    ``fan_in_fan_out=True`` for GPT-2 style ``Conv1D`` targets (PEFT also infers it).
    Targets are listed by full module path, so PEFT adapts exactly the modules the expert has.
    """
    from safetensors.torch import save as st_save

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = expert.metadata
    tensors: dict[str, torch.Tensor] = {}
    for module, (a, b) in expert.lora.items():
        tensors[f"{PEFT_PREFIX}{module}.{_A}.weight"] = a.detach().cpu().contiguous()
        tensors[f"{PEFT_PREFIX}{module}.{_B}.weight"] = b.detach().cpu().contiguous()
    for module, params in expert.full.items():
        for pname, t in params.items():
            tensors[f"{PEFT_PREFIX}{module}.{pname}"] = t.detach().cpu().contiguous()
    assert meta.rank is not None and meta.alpha is not None
    config: dict[str, Any] = {
        "peft_type": "LORA",
        "task_type": None,
        "base_model_name_or_path": base_model_name_or_path,
        "r": meta.rank,
        "lora_alpha": int(meta.alpha) if float(meta.alpha).is_integer() else meta.alpha,
        "use_rslora": meta.scaling == "rslora",
        "target_modules": sorted(expert.lora),
        "modules_to_save": sorted(expert.full) or None,
        "fan_in_fan_out": fan_in_fan_out,
        "bias": "none",
        "lora_dropout": 0.0,
        "inference_mode": True,
        "init_lora_weights": True,
        "rank_pattern": {},
        "alpha_pattern": {},
        "use_dora": False,
    }
    atomic_write(out / WEIGHTS_NAME, st_save(tensors, metadata={"format": "pt"}))
    atomic_write(out / CONFIG_NAME, (json.dumps(config, indent=2, sort_keys=True) + "\n").encode())
    return out
