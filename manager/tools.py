"""``coral import`` and ``coral backbone-hash``: subcommands the registry CLI picks up.

Both are click commands, registered under ``coral`` through the ``coral.commands``
entry-point group (``pyproject.toml``); each returns its exit status. Neither needs the
registry's server packages, so a robot without them runs them as
``python -m manager.tools import ...`` (:func:`main`). ``--push`` uploads through
:class:`manager.client.RegistryClient` (``POST {registry}/api/v1/experts``, parts ``file``
and ``metadata``).
"""

from __future__ import annotations

import re
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click

from manager.cli_support import CONTEXT_SETTINGS, Command, Group, examples, run_cli
from manager.errors import ConfigError, CoralError

__all__ = ["backbone_hash_command", "import_command", "main"]

_HASH_RE = re.compile(r"^[0-9a-fA-F]{64}$")


@click.command(
    "backbone-hash",
    cls=Command,
    epilog=examples(
        "coral backbone-hash ./my-vla-0.8b/",
        "coral backbone-hash model.safetensors",
        "BACKBONE=$(coral backbone-hash ./my-vla-0.8b/ | tail -n1)",
    ),
    help="Content hash of MODEL (a .safetensors file, a sharded folder with *.safetensors.index.json, or a model "
    "folder); prints the hex digest on the last line.",
    short_help="Content hash of a model (the hex digest on the last line).",
)
@click.argument("model")
def backbone_hash_command(model: str) -> int:
    from manager.hashing import backbone_hash, model_files

    files = model_files(model)
    print(
        f"hashing {len(files)} file(s): {', '.join(f.name for f in files[:4])}{' ...' if len(files) > 4 else ''}",
        file=sys.stderr,
    )
    print(backbone_hash(model))
    return 0


def _backbone(value: str | None) -> str | None:
    if value is None:
        return None
    if _HASH_RE.match(value.strip()):
        return value.strip().lower()
    if Path(value).exists():
        from manager.hashing import backbone_hash

        digest = backbone_hash(value)
        print(f"backbone {value}: {digest}", file=sys.stderr)
        return digest
    raise ConfigError(
        f"--backbone {value!r} is neither 64 hex digits nor a model file or folder",
        field="backbone",
        fix="Give the hash printed by `coral backbone-hash MODEL`, or the model path itself.",
    )


@click.command(
    "import",
    cls=Command,
    epilog=examples(
        'coral import ./adapter --instruction "stack the blocks" --backbone ./base-model --out stack.safetensors',
        "coral import ./lora-library --task-index coral_metas/task_index.json --backbone $BACKBONE "
        "--push --token $TOKEN",
        "coral import expert.safetensors --push --registry http://registry:8000",
    ),
    help=(
        "PEFT adapter (or a library of them) -> CORAL expert files; optionally push them.\n\n"
        "PATH is a PEFT adapter folder (adapter_config.json + adapter_model.safetensors), a library root "
        "(<suite>/<task_slug>/lora-<name>-step<N>/, the reference training's --lora-dir; the highest step per "
        "task is imported, with the instructions of its task_index.json, of --task-index FILE, or else of the "
        "folder names) or an expert file in the CORAL format (validated, then pushed)."
    ),
    short_help="PEFT adapter (or a library of them) -> CORAL expert files; optionally push them.",
)
@click.argument("source", metavar="PATH")
@click.option(
    "--out",
    help="output file (one adapter) or folder (default: ./<adapter>.safetensors, ./coral-experts/ for a library)",
)
@click.option("--backbone", help="backbone hash (64 hex), or a model file/folder to hash")
@click.option("--instruction", help="task instruction (one adapter)")
@click.option(
    "--task-index",
    metavar="FILE",
    help="a library's task index, kept apart from it (the reference's datasets/coral_metas/task_index.json; "
    "default: PATH/task_index.json, else the instructions are the folder names)",
)
@click.option("--name", help="expert name (one adapter)")
@click.option("--tag", multiple=True, help="tag (repeatable)")
@click.option("--push", is_flag=True, help="upload each expert to the registry")
@click.option("--registry", help="registry URL (default: CORAL_REGISTRY_URL)")
@click.option("--token", help="API token with scope write (default: CORAL_TOKEN)")
def import_command(
    source: str,
    out: str | None,
    backbone: str | None,
    instruction: str | None,
    task_index: str | None,
    name: str | None,
    tag: tuple[str, ...],
    push: bool,
    registry: str | None,
    token: str | None,
) -> int:
    from manager.format import validate_expert_file
    from manager.peft import CONFIG_NAME

    src = Path(source)
    backbone = _backbone(backbone)
    written: list[tuple[Path, dict[str, Any]]]
    adapter = (src / CONFIG_NAME).is_file()
    library = _is_library(src, adapter=adapter, task_index=task_index)
    if library:
        if instruction or name:
            raise ConfigError(
                "--instruction/--name apply to one adapter; a library's task index names its tasks", field="instruction"
            )
        written = _import_library(src, Path(out or "coral-experts"), backbone, tag, task_index)
    elif adapter:
        written = [_import_adapter(src, out, backbone, instruction, name, tag)]
    elif src.is_file():
        validate_expert_file(src, require=())
        print(f"{src}: a valid CORAL expert")
        written = [(src, {})]
    else:
        raise ConfigError(
            f"{src} is not an adapter folder, a library root or an expert file",
            field="path",
            fix=f"Point at a folder with {CONFIG_NAME}, a library root "
            "(<suite>/<task_slug>/lora-<name>-step<N>/), or a .safetensors expert.",
        )
    if push:
        _push(
            written,
            registry,
            token,
            {"task_instruction": instruction, "backbone_hash": backbone, "name": name, "tags": list(tag) or None},
        )
    return 0


def _is_library(src: Path, *, adapter: bool, task_index: str | None) -> bool:
    """A library root: it holds a task index, or (not being an adapter) checkpoints or a --task-index for them."""
    from manager.library import find_checkpoints
    from manager.task_index import TASK_INDEX

    library = src.is_dir() and (
        (src / TASK_INDEX).is_file() or (not adapter and (task_index is not None or bool(find_checkpoints(src))))
    )
    if task_index is not None and not library:
        raise ConfigError(
            f"--task-index names the instructions of a library; {src} is not a library root",
            field="task_index",
            fix="Point PATH at the folder holding <suite>/<task_slug>/lora-<name>-step<N>/, or drop --task-index.",
        )
    return library


def _import_library(
    src: Path, out_dir: Path, backbone: str | None, tag: tuple[str, ...], task_index: str | None
) -> list[tuple[Path, dict[str, Any]]]:
    """The highest step of each task of the library; each file with what to declare when it is pushed."""
    from manager.library import import_library
    from manager.task_index import TASK_INDEX

    if task_index is None and not (src / TASK_INDEX).is_file():
        print(
            f"{src} has no {TASK_INDEX}: the instructions are the folder names with '_' as spaces "
            f"(pass --task-index FILE for the instructions the library was trained with)",
            file=sys.stderr,
        )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        done = import_library(src, out_dir, backbone_hash=backbone, tags=list(tag), task_index=task_index)
    for w in caught:
        print(f"coral: warning: {w.message}", file=sys.stderr)
    origin = {"slug": " (instruction from the folder name)", "meta": " (instruction from its meta file)"}
    written: list[tuple[Path, dict[str, Any]]] = []
    for task, path in done:
        print(f"{task.expert_name}: {task.checkpoint} -> {path}{origin.get(task.instruction_from, '')}")
        written.append(
            (
                path,
                {
                    "task_instruction": task.instruction,
                    "name": task.expert_name,
                    "tags": [task.suite, f"step{task.step}", *tag],
                },
            )
        )
    return written


def _import_adapter(
    src: Path, out: str | None, backbone: str | None, instruction: str | None, name: str | None, tag: tuple[str, ...]
) -> tuple[Path, dict[str, Any]]:
    from manager.expert import save_expert
    from manager.peft import import_peft

    expert = import_peft(src, task_instruction=instruction, backbone_hash=backbone, name=name, tags=list(tag))
    if out and out.endswith(".safetensors"):
        out_file = Path(out)
    else:
        out_file = Path(out or ".") / f"{src.resolve().name}.safetensors"
    path = save_expert(expert, out_file)
    m = expert.metadata
    print(
        f"{src} -> {path} (rank {m.rank}, alpha {m.alpha:g}, {len(expert.lora)} targets, "
        f"{len(expert.full)} saved modules, {path.stat().st_size} bytes)"
    )
    return path, {}


def _push(
    written: list[tuple[Path, dict[str, Any]]], registry: str | None, token: str | None, options: dict[str, Any]
) -> None:
    """Upload each file, declaring the command's options, then what its import said, then its header's alpha."""
    from manager.client import RegistryClient
    from manager.format import parse_header

    with RegistryClient(registry, token) as client:
        for file, meta in written:
            declared = {k: v for k, v in {**options, **meta}.items() if v}
            header = parse_header(file).metadata
            if "alpha" not in declared and "alpha" in header:
                declared["alpha"] = float(header["alpha"])
            record, created = client.upload_expert(file, declared)
            print(
                f"{'uploaded' if created else 'already there'}: {file.name} -> expert {record.get('id')} "
                f"sha256 {record.get('sha256')}"
            )


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m manager.tools import ...``: the two commands without the registry CLI."""
    group = Group(
        "coral",
        commands=[import_command, backbone_hash_command],
        context_settings=CONTEXT_SETTINGS,
        help="The coral commands of the robot side (the registry's `coral` has them too).",
        epilog=examples(
            'python -m manager.tools import ./adapter --instruction "stack the blocks" --backbone ./base-model',
            "python -m manager.tools backbone-hash ./my-vla-0.8b/",
        ),
    )
    try:
        return run_cli(group, argv, prog="coral")
    except (CoralError, FileNotFoundError) as exc:
        print(f"coral: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
