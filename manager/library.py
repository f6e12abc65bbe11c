"""CORAL training libraries: one expert per task from the reference training code's output.

A library (its ``--lora-dir``) is laid out as::

    <root>/<suite>/<task_slug>/lora-<suite>_<task_slug>-step<N>/   one PEFT adapter folder per checkpoint

(any ``lora-<name>-step<N>`` folder name; other files and folders beside them are ignored).
The checkpoint with the highest step of each task is imported (:mod:`manager.peft`). The
instructions come from a task index (:mod:`manager.task_index`): ``<root>/task_index.json``,
or one given by path (``task_index=``, ``coral import --task-index``). Without one the
instruction is read off the slug, with a warning where the slug is as long as the
reference's cut, since its instruction is then probably cut short.
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from manager.errors import MetadataError
from manager.expert import save_expert
from manager.peft import CONFIG_NAME, import_peft
from manager.task_index import SLUG_MAX, TASK_INDEX, IndexEntries, instruction_from_slug, read_task_index

__all__ = ["LibraryTask", "find_checkpoints", "find_library", "import_library"]

_CHECKPOINT_RE = re.compile(r"^lora-(?P<name>.+)-step(?P<step>\d+)$")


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


def find_library(
    root: str | os.PathLike[str], *, task_index: str | os.PathLike[str] | None = None
) -> list[LibraryTask]:
    """The tasks of a library with the checkpoint to import for each (highest step wins).

    The instructions come from ``task_index`` when given, else from ``<root>/task_index.json``
    when there is one, else from the slugs (warning when one may be cut short).
    """
    base = Path(root)
    index_path = Path(task_index) if task_index is not None else base / TASK_INDEX
    index = read_task_index(index_path) if task_index is not None or index_path.is_file() else None
    best = find_checkpoints(base)
    if not best:
        raise MetadataError(
            f"{base} holds no <suite>/<task_slug>/lora-<name>-step<N>/ adapter folders",
            field="path",
            fix="Point at the training output root (the reference's --lora-dir, e.g. lora_adapters/coral_libero_r16).",
        )
    if index is None:
        return _tasks_from_slugs(base, best)
    return _tasks_from_index(index, index_path, best)


def _tasks_from_slugs(base: Path, best: dict[tuple[str, str], tuple[int, Path]]) -> list[LibraryTask]:
    tasks = []
    for (s, t), (step, ckpt) in sorted(best.items()):
        text = instruction_from_slug(t)
        if not text:
            raise MetadataError(
                f"{base}/{s}/{t}: the folder name gives no instruction",
                field="task_index",
                fix="Pass the task index (coral import --task-index FILE).",
            )
        tasks.append(
            LibraryTask(
                suite=s,
                slug=t,
                instruction=text,
                adapter_dir=ckpt,
                checkpoint=ckpt.name,
                step=step,
                instruction_from="slug",
            )
        )
    cut = [f"{t.suite}/{t.slug}" for t in tasks if t.maybe_truncated]
    if cut:
        warnings.warn(
            f"no task index, so the instructions are the folder names; {len(cut)} of them are {SLUG_MAX} characters "
            f"long, where the reference training script cuts slugs, so their instructions are probably cut short: "
            f"{', '.join(cut)}. Pass the task index (coral import --task-index FILE; the reference writes "
            f"datasets/coral_metas/task_index.json) to import the full instructions.",
            UserWarning,
            stacklevel=3,  # find_library's caller
        )
    return tasks


def _tasks_from_index(
    index: IndexEntries, index_path: Path, best: dict[tuple[str, str], tuple[int, Path]]
) -> list[LibraryTask]:
    unknown = sorted(f"{s}/{t}" for s, t in best if (s, t) not in index)
    if unknown:
        raise MetadataError(
            f"{index_path} gives no instruction for {unknown}",
            field=TASK_INDEX,
            fix="Add an entry with the task's suite, slug (its folder name) and instruction, or pass "
            "the index the library was trained from with --task-index.",
        )
    return [
        LibraryTask(
            suite=s,
            slug=t,
            instruction=index[(s, t)][0],
            adapter_dir=ckpt,
            checkpoint=ckpt.name,
            step=step,
            instruction_from=index[(s, t)][1],
        )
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
        (
            task,
            import_peft(
                task.adapter_dir,
                task_instruction=task.instruction,
                backbone_hash=backbone_hash,
                name=task.expert_name,
                tags=(task.suite, f"step{task.step}", *tags),
            ),
        )
        for task in find_library(root, task_index=task_index)
    ]
    return [(task, save_expert(expert, out / task.suite / f"{task.slug}.safetensors")) for task, expert in experts]
