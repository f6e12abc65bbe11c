"""PEFT LoRA adapters <-> CORAL experts, and whole CORAL training libraries.

A PEFT adapter folder holds ``adapter_config.json`` and ``adapter_model.safetensors``
with keys ``base_model.model.<path>.lora_A.weight`` / ``.lora_B.weight`` and, for
``modules_to_save``, the saved module's parameters: ``base_model.model.<path>.<param>``
(what PEFT >= 0.12 writes) or ``...<path>.modules_to_save.<adapter>.<param>`` (the
in-memory form, which older exports contain). ``adapter_model.bin`` is a pickle and is
never loaded.

A library (the reference training code's output, its ``--lora-dir``) is laid out as::

    <root>/<suite>/<task_slug>/lora-<suite>_<task_slug>-step<N>/   one PEFT adapter folder per checkpoint

(any ``lora-<name>-step<N>`` folder name; other files and folders beside them are ignored).
The checkpoint with the highest step of each task is imported. The instructions come from a
task index: ``<root>/task_index.json``, or one given by path (``task_index=``, ``coral import
--task-index``), as the reference keeps it apart in ``datasets/coral_metas/task_index.json``
and writes it::

    [{"suite": "libero_10", "slug": "put_the_bowl_on_the_plate",
      "meta_path": "./datasets/coral_metas/libero_10_put_the_bowl_on_the_plate.json",
      "task": "put the bowl on the plate"}, ...]

``instruction``, ``task_instruction``, ``language``, ``prompt`` or ``language_instruction``
may stand for ``task``. An entry without an instruction takes it from its ``meta_path`` file
(an absolute path, a path relative to the index, or the file's name beside the index): a
top-level instruction key, or the one ``task`` its ``datalist`` items agree on. Also read: ``{"tasks": [...the same list...]}``,
``{"libero_10/put_the_bowl_on_the_plate": "put the bowl on the plate"}``,
``{"libero_10": {"put_the_bowl_on_the_plate": "put the bowl on the plate"}}`` and entries
``{"suite", "task": <slug>, "instruction"}`` (an older shape: ``task`` is the slug there).

Without an index the instruction is the slug with ``_`` (and ``-``) as spaces, the prompt the
reference server derives then; the reference cuts slugs (``re.sub("[^a-z0-9]+", "_", text.lower())``) at
80 characters, so a slug that long gives a warning: its instruction is probably cut short.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from manager.errors import MetadataError, NotSafetensorsError, TensorSpecError, UnpairedLoraError, UnsupportedLayerError
from manager.expert import Expert, save_expert
from manager.format import LORA_A_SUFFIX, LORA_B_SUFFIX, ExpertMetadata, target_matches
from manager.fs import atomic_write

__all__ = [
    "LibraryTask", "export_peft", "find_checkpoints", "find_library", "import_library", "import_peft",
    "instruction_from_slug",
]

CONFIG_NAME = "adapter_config.json"
WEIGHTS_NAME = "adapter_model.safetensors"
PICKLE_WEIGHTS_NAME = "adapter_model.bin"
PEFT_PREFIX = "base_model.model."
TASK_INDEX = "task_index.json"
SLUG_MAX = 80  # the reference training script cuts slugs at 80 characters
# "task" is the reference's key for the instruction; "prompt" and "language_instruction"
# are the keys its server and the LIBERO data read it from.
_INSTRUCTION_KEYS: tuple[str, ...] = ("task", "instruction", "task_instruction", "language", "prompt", "language_instruction")

_A = LORA_A_SUFFIX[1:]  # "lora_A": PEFT's module name for the factor
_B = LORA_B_SUFFIX[1:]
_CHECKPOINT_RE = re.compile(r"^lora-(?P<name>.+)-step(?P<step>\d+)$")


def _read_config(adapter_dir: Path) -> dict[str, Any]:
    cfg_path = adapter_dir / CONFIG_NAME
    if not cfg_path.is_file():
        raise MetadataError(f"{adapter_dir} has no {CONFIG_NAME}: not a PEFT adapter folder", field=CONFIG_NAME,
                            fix="Point at the folder PEFT's save_pretrained wrote (adapter_config.json + adapter_model.safetensors).")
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
        raise MetadataError(f"{where}: peft_type {peft_type!r} is not LORA", field="peft_type",
                            fix="Only LoRA adapters can become CORAL experts.")
    try:
        r = int(cfg["r"])
        alpha = float(cfg.get("lora_alpha", r))
    except (KeyError, TypeError, ValueError):
        raise MetadataError(f"{where}: 'r' and 'lora_alpha' must be numbers", field="r") from None
    for key, default in (("use_dora", False), ("lora_bias", False), ("target_parameters", None), ("layer_replication", None)):
        if cfg.get(key) not in (default, None, False, [], {}):
            raise MetadataError(f"{where}: {key}={cfg[key]!r} is not supported by the CORAL format", field=key,
                                fix="Train a plain LoRA adapter (no DoRA, no LoRA bias, no parameter targets).")
    if cfg.get("bias", "none") not in ("none", None):
        raise MetadataError(f"{where}: bias={cfg['bias']!r} trains base biases, which a CORAL expert cannot carry",
                            field="bias", fix="Use bias='none', or list the modules in modules_to_save.")
    for key, base in (("rank_pattern", r), ("alpha_pattern", alpha)):
        pattern = cfg.get(key) or {}
        odd = {k: v for k, v in pattern.items() if float(v) != float(base)}
        if odd:
            raise MetadataError(
                f"{where}: {key} gives some modules another {'rank' if key == 'rank_pattern' else 'alpha'} ({odd}); "
                f"a CORAL expert has one rank and one alpha",
                field=key, fix="Retrain with a uniform r and lora_alpha, or split the adapter into one expert per setting.",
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
            if parts[start:start + n] == eparts:
                rest = parts[start + n:]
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
    weights = d / WEIGHTS_NAME
    if not weights.is_file():
        if (d / PICKLE_WEIGHTS_NAME).is_file():
            raise NotSafetensorsError(
                f"{d} holds {PICKLE_WEIGHTS_NAME}, a pickle; CORAL never unpickles files",
                field=PICKLE_WEIGHTS_NAME,
                fix="Re-save the adapter with safetensors: model.save_pretrained(dir, safe_serialization=True).",
            )
        raise NotSafetensorsError(f"{d} has no {WEIGHTS_NAME}", field=WEIGHTS_NAME)
    from safetensors.torch import load_file

    raw = load_file(str(weights))
    saved_names = tuple(cfg.get("modules_to_save") or ())
    a_t: dict[str, torch.Tensor] = {}
    b_t: dict[str, torch.Tensor] = {}
    full: dict[str, dict[str, torch.Tensor]] = {}
    for key, tensor in raw.items():
        path = key[len(PEFT_PREFIX):] if key.startswith(PEFT_PREFIX) else key
        parts = path.split(".")
        if "lora_embedding_A" in parts or "lora_embedding_B" in parts:
            raise UnsupportedLayerError(f"{d}: {key!r} adapts an embedding; CORAL merges Linear and Conv1D layers only",
                                        field=key)
        factor = next((i for i, p in enumerate(parts) if p in (_A, _B)), None)
        if factor is not None:
            # PEFT's lora.MultiheadAttention wraps its out_proj: "<mha>.base_layer.out_proj" is "<mha>.out_proj"
            module = ".".join(p for p in parts[:factor] if p != "base_layer")
            tail = parts[factor + 1:]
            if tail and tail[0] not in ("weight",):  # ...lora_A.<adapter>.weight (in-memory form)
                tail = tail[1:]
            if tail != ["weight"]:
                raise TensorSpecError(f"{d}: unexpected LoRA tensor {key!r}", field=key,
                                      fix="Only lora_A.weight and lora_B.weight are expected (no lora bias).")
            (a_t if parts[factor] == _A else b_t)[module] = tensor
            continue
        owner = _saved_owner(path, saved_names)
        if owner is None:
            raise MetadataError(
                f"{d}: tensor {key!r} is neither a LoRA factor nor part of modules_to_save {list(saved_names)}",
                field=key,
            )
        module, param = owner
        full.setdefault(module, {})[param] = tensor
    for module in sorted(set(a_t) ^ set(b_t)):
        have, missing = (_A, _B) if module in a_t else (_B, _A)
        raise UnpairedLoraError(f"{d}: module {module!r} has {have} but no {missing}", field=f"{module}.{missing}")
    if not a_t:
        raise UnpairedLoraError(f"{d}: the adapter holds no LoRA factors", field=WEIGHTS_NAME)
    # One dtype for all factors: upcast (exact) when A and B were saved in different precisions.
    dtypes = {t.dtype for t in (*a_t.values(), *b_t.values())}
    common = dtypes.pop() if len(dtypes) == 1 else torch.float32
    lora = {m: (a_t[m].to(common).contiguous(), b_t[m].to(common).contiguous()) for m in sorted(a_t)}
    from manager.merge.plan import check_mergeable

    check_mergeable(str(d), lora, full)  # what activate would refuse in the adapter itself, refused here
    targets_cfg = cfg.get("target_modules")
    leafs = sorted({m.rsplit(".", 1)[-1] for m in lora})
    if isinstance(targets_cfg, list) and all(isinstance(t, str) for t in targets_cfg):
        # Keep the config's names where they describe the modules present (PEFT's suffix rule).
        used = sorted(t for t in targets_cfg if any(target_matches(m, t) for m in lora))
        targets = used if all(any(target_matches(m, t) for t in used) for m in lora) else leafs
    else:
        targets = leafs  # a regex (str) or "all-linear": name the modules found instead
    meta = ExpertMetadata(
        task_instruction=task_instruction,
        backbone_hash=backbone_hash,
        rank=r,
        alpha=alpha,
        scaling="rslora" if rslora else "standard",
        target_modules=tuple(targets),
        modules_to_save=tuple(sorted(full)),
        name=name,
        tags=tuple(tags),
    )
    meta = ExpertMetadata.from_mapping(meta.to_header(), source=str(d))  # the same checks as a file header
    return Expert(metadata=replace(meta, tags=tuple(tags)), lora=lora, full=full, source=d.resolve())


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


# ============================================================================ libraries
@dataclass(frozen=True)
class LibraryTask:
    """One task of a library and the checkpoint chosen for it (the highest step)."""

    suite: str
    slug: str
    instruction: str
    adapter_dir: Path
    checkpoint: str  # the lora-<name>-step<N> folder name
    step: int
    instruction_from: str = "index"  # "index", "meta" (the entry's meta_path file) or "slug" (no index)

    @property
    def expert_name(self) -> str:
        """``<suite>.<slug>``: the registry's names allow letters, digits and ``_ . + = @ -`` (no ``/``)."""
        return re.sub(r"[^A-Za-z0-9_.+=@-]", "-", f"{self.suite}.{self.slug}")[:200].lstrip(".")

    @property
    def maybe_truncated(self) -> bool:
        """The instruction was read off a slug as long as the reference's cut, so it may end early."""
        return self.instruction_from == "slug" and len(self.slug) >= SLUG_MAX


_INDEX_FIX = ('Write each entry as the reference training script does: {"suite": "libero_10", "slug": "<the folder name>", '
              '"task": "<the instruction>"} ("instruction" may stand for "task"; "meta_path" is optional).')


def instruction_from_slug(slug: str) -> str:
    """The reference server's prompt for a task without an index: the slug with separators as spaces."""
    return " ".join(slug.replace("_", " ").replace("-", " ").split())


def _text_field(obj: Mapping[str, Any], keys: Iterable[str], where: str, fix: str, prefix: str = "") -> str | None:
    """The first of ``keys`` present in ``obj``, which must then hold a non-empty string (error field: prefix + key)."""
    for key in keys:
        if key in obj:
            value = obj[key]
            if not isinstance(value, str) or not value.strip():
                raise MetadataError(f"{where}: {key!r} must be a non-empty string, not {value!r}",
                                    field=prefix + key, fix=fix)
            return value.strip()
    return None


def _meta_candidates(meta_path: str, index_path: Path) -> list[Path]:
    # The reference writes meta_path relative to the directory training ran in
    # ("./datasets/coral_metas/<suite>_<slug>.json") and the meta files beside the index,
    # so the file's name beside the index is tried after the path itself.
    p = Path(meta_path)
    if p.is_absolute():
        return [p, index_path.parent / p.name]
    return list(dict.fromkeys([index_path.parent / p, index_path.parent / p.name]))


def _instruction_from_meta(meta_path: Any, index_path: Path, where: str) -> str:
    """The instruction of a reference meta file (``datalist[*].task``, or a top-level key)."""
    fix = f'Add "task": "<the instruction>" to the entry, or point "meta_path" at the task\'s meta file (beside {index_path.name} or relative to it).'
    if not isinstance(meta_path, str) or not meta_path.strip():
        raise MetadataError(f"{where} has no instruction, and its 'meta_path' is not a path: {meta_path!r}",
                            field="meta_path", fix=fix)
    tried = _meta_candidates(meta_path.strip(), index_path)
    found = next((c for c in tried if c.is_file()), None)
    if found is None:
        raise MetadataError(f"{where} has no instruction ('task'), and its meta_path {meta_path!r} is no readable file "
                            f"(looked at {', '.join(str(c) for c in tried)})", field="meta_path", fix=fix)
    try:
        meta = json.loads(found.read_text())
    except (OSError, ValueError) as exc:
        raise MetadataError(f"{where}: its meta file {found} is not JSON: {exc}", field="meta_path", fix=fix) from None
    if not isinstance(meta, dict):
        raise MetadataError(f"{where}: its meta file {found} does not hold a JSON object", field="meta_path", fix=fix)
    here = f"{where}: its meta file {found}"
    text = _text_field(meta, _INSTRUCTION_KEYS, here, fix, prefix="meta_path.")
    if text is not None:
        return text
    items = meta.get("datalist")
    found_texts = set()
    for n, item in enumerate(items if isinstance(items, list) else []):
        if isinstance(item, dict):
            found_texts.add(_text_field(item, _INSTRUCTION_KEYS, f"{here} datalist[{n}]", fix, prefix="meta_path."))
    texts = sorted(t for t in found_texts if t is not None)
    if len(texts) == 1:
        return texts[0]
    if texts:
        raise MetadataError(f"{here} holds {len(texts)} different instructions in its datalist: {texts}",
                            field="meta_path", fix='Give the entry its own "task" (the instruction this expert is for).')
    raise MetadataError(f"{here} names no instruction (no 'task', 'prompt' or 'language_instruction', "
                        f"at the top or in 'datalist')", field="meta_path", fix=fix)


def _index_entries(data: Any, where: Path) -> dict[tuple[str, str], tuple[str, str]]:
    """``{(suite, slug): (instruction, where it was read: "index" or "meta")}``."""

    def from_list(items: Any) -> dict[tuple[str, str], tuple[str, str]]:
        out: dict[tuple[str, str], tuple[str, str]] = {}
        first: dict[tuple[str, str], int] = {}
        if not isinstance(items, list):
            raise MetadataError(f"{where}: 'tasks' must be a list", field=TASK_INDEX, fix=_INDEX_FIX)
        for i, item in enumerate(items):
            if not isinstance(item, dict):
                raise MetadataError(f"{where}: entry {i} is not an object: {item!r}", field=f"{TASK_INDEX}[{i}]", fix=_INDEX_FIX)
            slug_key, text_keys = "slug", _INSTRUCTION_KEYS
            if "slug" not in item and "task" in item and any(k in item for k in _INSTRUCTION_KEYS[1:]):
                slug_key, text_keys = "task", _INSTRUCTION_KEYS[1:]  # the older shape: "task" names the slug
            names = []
            for key in ("suite", slug_key):
                value = item.get(key)
                if not isinstance(value, str) or not value.strip():
                    got = "it is missing" if key not in item else f"it is {value!r}"
                    raise MetadataError(f"{where}: entry {i} needs a non-empty string {key!r} ({got}): {item!r}",
                                        field=f"{TASK_INDEX}[{i}].{key}", fix=_INDEX_FIX)
                names.append(value.strip())
            key2 = (names[0], names[1])
            label = f"{where}: entry {i} ({names[0]}/{names[1]})"
            text = _text_field(item, text_keys, label, _INDEX_FIX, prefix=f"{TASK_INDEX}[{i}].")
            source = "index"
            if text is None:
                if "meta_path" not in item:
                    raise MetadataError(f"{label} has no instruction: none of {list(text_keys)} is there",
                                        field=f"{TASK_INDEX}[{i}].task", fix=_INDEX_FIX)
                text, source = _instruction_from_meta(item["meta_path"], where, label), "meta"
            if key2 in out and out[key2][0] != text:
                raise MetadataError(
                    f"{where}: entries {first[key2]} and {i} both name {names[0]}/{names[1]}, with different instructions "
                    f"({out[key2][0]!r} and {text!r})", field=f"{TASK_INDEX}[{i}].slug",
                    fix="Give each task its own slug (and adapter folder); slugs cut at 80 characters can collide.")
            first.setdefault(key2, i)
            out[key2] = (text, source)
        return out

    if isinstance(data, list):
        return from_list(data)
    if isinstance(data, dict) and "tasks" in data:
        return from_list(data["tasks"])
    if isinstance(data, dict):
        mapping_fix = 'Use {"<suite>/<slug>": "<instruction>"} or the reference\'s list of {"suite", "slug", "task"}.'
        out: dict[tuple[str, str], tuple[str, str]] = {}
        for key, value in data.items():
            pairs = ([(key.split("/", 1), value)] if isinstance(value, str) and "/" in key
                     else [([key, slug], text) for slug, text in value.items()] if isinstance(value, dict) else [])
            if not pairs or not all(isinstance(t, str) and t.strip() and all(n.strip() for n in ss) for ss, t in pairs):
                raise MetadataError(f"{where}: cannot read entry {key!r}: {value!r}", field=f"{TASK_INDEX}[{key!r}]",
                                    fix=mapping_fix)
            for (suite, slug), text in pairs:
                out[(suite, slug)] = (text.strip(), "index")
        return out
    raise MetadataError(f"{where}: must be a JSON list or object", field=TASK_INDEX, fix=_INDEX_FIX)


def _read_index(index_path: Path) -> dict[tuple[str, str], tuple[str, str]]:
    if not index_path.is_file():
        raise MetadataError(f"task index {index_path} is not a file", field="task_index",
                            fix="Give the path of the library's task_index.json (the reference training script "
                                "writes it to datasets/coral_metas/task_index.json).")
    try:
        data = json.loads(index_path.read_text())
    except (OSError, ValueError) as exc:
        raise MetadataError(f"{index_path} is not JSON: {exc}", field=TASK_INDEX,
                            fix="Fix the file, or leave it out to take the instructions from the folder names.") from None
    return _index_entries(data, index_path)


def find_checkpoints(root: str | os.PathLike[str]) -> dict[tuple[str, str], tuple[int, Path]]:
    """``{(suite, slug): (step, folder)}`` of the highest ``lora-<name>-step<N>`` under each task."""
    best: dict[tuple[str, str], tuple[int, Path]] = {}
    for cfg in sorted(Path(root).glob(f"*/*/*/{CONFIG_NAME}")):
        ckpt = cfg.parent
        m = _CHECKPOINT_RE.match(ckpt.name)
        if not m:
            continue
        key = (ckpt.parent.parent.name, ckpt.parent.name)
        step = int(m.group("step"))
        if key not in best or step > best[key][0]:
            best[key] = (step, ckpt)
    return best


def find_library(root: str | os.PathLike[str], *, task_index: str | os.PathLike[str] | None = None) -> list[LibraryTask]:
    """The tasks of a library with the checkpoint to import for each (highest step wins).

    The instructions come from ``task_index`` when given, else from ``<root>/task_index.json``
    when there is one, else from the slugs (warning when one may be cut short).
    """
    base = Path(root)
    index_path = Path(task_index) if task_index is not None else base / TASK_INDEX
    index = _read_index(index_path) if task_index is not None or index_path.is_file() else None
    best = find_checkpoints(base)
    if not best:
        raise MetadataError(f"{base} holds no <suite>/<task_slug>/lora-<name>-step<N>/ adapter folders", field="path",
                            fix="Point at the training output root (the reference's --lora-dir, e.g. lora_adapters/coral_libero_r16).")
    if index is None:
        tasks = []
        for (s, t), (step, ckpt) in sorted(best.items()):
            text = instruction_from_slug(t)
            if not text:
                raise MetadataError(f"{base}/{s}/{t}: the folder name gives no instruction", field="task_index",
                                    fix="Pass the task index (coral import --task-index FILE).")
            tasks.append(LibraryTask(suite=s, slug=t, instruction=text, adapter_dir=ckpt, checkpoint=ckpt.name, step=step,
                                     instruction_from="slug"))
        cut = [f"{t.suite}/{t.slug}" for t in tasks if t.maybe_truncated]
        if cut:
            warnings.warn(
                f"no task index, so the instructions are the folder names; {len(cut)} of them are {SLUG_MAX} characters "
                f"long, where the reference training script cuts slugs, so their instructions are probably cut short: "
                f"{', '.join(cut)}. Pass the task index (coral import --task-index FILE; the reference writes "
                f"datasets/coral_metas/task_index.json) to import the full instructions.",
                UserWarning, stacklevel=2,
            )
        return tasks
    unknown = sorted(f"{s}/{t}" for s, t in best if (s, t) not in index)
    if unknown:
        raise MetadataError(f"{index_path} gives no instruction for {unknown}", field=TASK_INDEX,
                            fix="Add an entry with the task's suite, slug (its folder name) and instruction, or pass "
                                "the index the library was trained from with --task-index.")
    return [
        LibraryTask(suite=s, slug=t, instruction=index[(s, t)][0], adapter_dir=ckpt, checkpoint=ckpt.name, step=step,
                    instruction_from=index[(s, t)][1])
        for (s, t), (step, ckpt) in sorted(best.items())
    ]


def import_library(
    root: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    backbone_hash: str | None,
    tags: Iterable[str] = (),
    task_index: str | os.PathLike[str] | None = None,
) -> list[tuple[LibraryTask, Path]]:
    """Turn every task's best checkpoint into ``<out_dir>/<suite>/<slug>.safetensors``.

    Every checkpoint is read and checked before the first file is written, so a library
    with one bad adapter or index entry leaves ``out_dir`` as it was.
    """
    out = Path(out_dir)
    tags = tuple(tags)
    experts = [
        (task, import_peft(task.adapter_dir, task_instruction=task.instruction, backbone_hash=backbone_hash,
                           name=task.expert_name, tags=(task.suite, f"step{task.step}", *tags)))
        for task in find_library(root, task_index=task_index)
    ]
    return [(task, save_expert(expert, out / task.suite / f"{task.slug}.safetensors")) for task, expert in experts]
