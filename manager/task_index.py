"""Task indexes: which instruction each task of a CORAL training library is for.

The reference training code writes the index as ``task_index.json`` (it keeps it apart, in
``datasets/coral_metas/task_index.json``)::

    [{"suite": "libero_10", "slug": "put_the_bowl_on_the_plate",
      "meta_path": "./datasets/coral_metas/libero_10_put_the_bowl_on_the_plate.json",
      "task": "put the bowl on the plate"}, ...]

``instruction``, ``task_instruction``, ``language``, ``prompt`` or ``language_instruction``
may stand for ``task``. An entry without an instruction takes it from its ``meta_path`` file
(an absolute path, a path relative to the index, or the file's name beside the index): a
top-level instruction key, or the one ``task`` its ``datalist`` items agree on. Also read:
``{"tasks": [...the same list...]}``,
``{"libero_10/put_the_bowl_on_the_plate": "put the bowl on the plate"}``,
``{"libero_10": {"put_the_bowl_on_the_plate": "put the bowl on the plate"}}`` and entries
``{"suite", "task": <slug>, "instruction"}`` (an older shape: ``task`` is the slug there).

Without an index the instruction is the slug with ``_`` (and ``-``) as spaces, the prompt the
reference server derives then (:func:`instruction_from_slug`); the reference cuts slugs
(``re.sub("[^a-z0-9]+", "_", text.lower())``) at :data:`SLUG_MAX` characters.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from manager.errors import MetadataError

__all__ = ["SLUG_MAX", "TASK_INDEX", "IndexEntries", "instruction_from_slug", "read_task_index"]


TASK_INDEX = "task_index.json"
SLUG_MAX = 80  # the reference training script cuts slugs at 80 characters
# "task" is the reference's key for the instruction; "prompt" and "language_instruction"
# are the keys its server and the LIBERO data read it from.
_INSTRUCTION_KEYS: tuple[str, ...] = (
    "task",
    "instruction",
    "task_instruction",
    "language",
    "prompt",
    "language_instruction",
)

#: ``{(suite, slug): (instruction, where it was read: "index" or "meta")}``
IndexEntries = dict[tuple[str, str], tuple[str, str]]

_INDEX_FIX = (
    'Write each entry as the reference training script does: {"suite": "libero_10", "slug": "<the folder name>", '
    '"task": "<the instruction>"} ("instruction" may stand for "task"; "meta_path" is optional).'
)


def instruction_from_slug(slug: str) -> str:
    """The reference server's prompt for a task without an index: the slug with separators as spaces."""
    return " ".join(slug.replace("_", " ").replace("-", " ").split())


def _text_field(obj: Mapping[str, Any], keys: Iterable[str], where: str, fix: str, prefix: str = "") -> str | None:
    """The first of ``keys`` present in ``obj``, which must then hold a non-empty string (error field: prefix + key)."""
    for key in keys:
        if key in obj:
            value = obj[key]
            if not isinstance(value, str) or not value.strip():
                raise MetadataError(
                    f"{where}: {key!r} must be a non-empty string, not {value!r}", field=prefix + key, fix=fix
                )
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
    fix = (
        'Add "task": "<the instruction>" to the entry, or point "meta_path" at the task\'s meta file '
        f"(beside {index_path.name} or relative to it)."
    )
    if not isinstance(meta_path, str) or not meta_path.strip():
        raise MetadataError(
            f"{where} has no instruction, and its 'meta_path' is not a path: {meta_path!r}", field="meta_path", fix=fix
        )
    tried = _meta_candidates(meta_path.strip(), index_path)
    found = next((c for c in tried if c.is_file()), None)
    if found is None:
        raise MetadataError(
            f"{where} has no instruction ('task'), and its meta_path {meta_path!r} is no readable file "
            f"(looked at {', '.join(str(c) for c in tried)})",
            field="meta_path",
            fix=fix,
        )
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
        raise MetadataError(
            f"{here} holds {len(texts)} different instructions in its datalist: {texts}",
            field="meta_path",
            fix='Give the entry its own "task" (the instruction this expert is for).',
        )
    raise MetadataError(
        f"{here} names no instruction (no 'task', 'prompt' or 'language_instruction', at the top or in 'datalist')",
        field="meta_path",
        fix=fix,
    )


def read_task_index(index_path: Path) -> IndexEntries:
    """The instructions of a task index file (any of the shapes in the module docstring)."""
    if not index_path.is_file():
        raise MetadataError(
            f"task index {index_path} is not a file",
            field="task_index",
            fix="Give the path of the library's task_index.json (the reference training script "
            "writes it to datasets/coral_metas/task_index.json).",
        )
    try:
        data = json.loads(index_path.read_text())
    except (OSError, ValueError) as exc:
        raise MetadataError(
            f"{index_path} is not JSON: {exc}",
            field=TASK_INDEX,
            fix="Fix the file, or leave it out to take the instructions from the folder names.",
        ) from None
    return _index_entries(data, index_path)


def _index_entries(data: Any, where: Path) -> IndexEntries:
    if isinstance(data, list):
        return _entries_from_list(data, where)
    if isinstance(data, dict) and "tasks" in data:
        return _entries_from_list(data["tasks"], where)
    if isinstance(data, dict):
        return _entries_from_mapping(data, where)
    raise MetadataError(f"{where}: must be a JSON list or object", field=TASK_INDEX, fix=_INDEX_FIX)


def _entries_from_list(items: Any, where: Path) -> IndexEntries:
    """The reference's list of entries; two entries may name one task only with one instruction."""
    out: IndexEntries = {}
    first: dict[tuple[str, str], int] = {}
    if not isinstance(items, list):
        raise MetadataError(f"{where}: 'tasks' must be a list", field=TASK_INDEX, fix=_INDEX_FIX)
    for i, item in enumerate(items):
        key, text, source = _list_entry(item, i, where)
        if key in out and out[key][0] != text:
            raise MetadataError(
                f"{where}: entries {first[key]} and {i} both name {key[0]}/{key[1]}, with different instructions "
                f"({out[key][0]!r} and {text!r})",
                field=f"{TASK_INDEX}[{i}].slug",
                fix="Give each task its own slug (and adapter folder); slugs cut at 80 characters can collide.",
            )
        first.setdefault(key, i)
        out[key] = (text, source)
    return out


def _list_entry(item: Any, i: int, where: Path) -> tuple[tuple[str, str], str, str]:
    """((suite, slug), instruction, "index" or "meta") of entry ``i``."""
    if not isinstance(item, dict):
        raise MetadataError(
            f"{where}: entry {i} is not an object: {item!r}", field=f"{TASK_INDEX}[{i}]", fix=_INDEX_FIX
        )
    slug_key, text_keys = "slug", _INSTRUCTION_KEYS
    if "slug" not in item and "task" in item and any(k in item for k in _INSTRUCTION_KEYS[1:]):
        slug_key, text_keys = "task", _INSTRUCTION_KEYS[1:]  # the older shape: "task" names the slug
    names = []
    for key in ("suite", slug_key):
        value = item.get(key)
        if not isinstance(value, str) or not value.strip():
            got = "it is missing" if key not in item else f"it is {value!r}"
            raise MetadataError(
                f"{where}: entry {i} needs a non-empty string {key!r} ({got}): {item!r}",
                field=f"{TASK_INDEX}[{i}].{key}",
                fix=_INDEX_FIX,
            )
        names.append(value.strip())
    label = f"{where}: entry {i} ({names[0]}/{names[1]})"
    text = _text_field(item, text_keys, label, _INDEX_FIX, prefix=f"{TASK_INDEX}[{i}].")
    if text is not None:
        return (names[0], names[1]), text, "index"
    if "meta_path" not in item:
        raise MetadataError(
            f"{label} has no instruction: none of {list(text_keys)} is there",
            field=f"{TASK_INDEX}[{i}].task",
            fix=_INDEX_FIX,
        )
    return (names[0], names[1]), _instruction_from_meta(item["meta_path"], where, label), "meta"


def _entries_from_mapping(data: dict[str, Any], where: Path) -> IndexEntries:
    """``{"<suite>/<slug>": "<instruction>"}`` or ``{"<suite>": {"<slug>": "<instruction>"}}``."""
    mapping_fix = 'Use {"<suite>/<slug>": "<instruction>"} or the reference\'s list of {"suite", "slug", "task"}.'
    out: IndexEntries = {}
    for key, value in data.items():
        pairs = (
            [(key.split("/", 1), value)]
            if isinstance(value, str) and "/" in key
            else [([key, slug], text) for slug, text in value.items()]
            if isinstance(value, dict)
            else []
        )
        if not pairs or not all(isinstance(t, str) and t.strip() and all(n.strip() for n in ss) for ss, t in pairs):
            raise MetadataError(
                f"{where}: cannot read entry {key!r}: {value!r}", field=f"{TASK_INDEX}[{key!r}]", fix=mapping_fix
            )
        for (suite, slug), text in pairs:
            out[(suite, slug)] = (text.strip(), "index")
    return out
