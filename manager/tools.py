"""``coral import`` and ``coral backbone-hash``: subcommands the registry CLI picks up.

``registry/cli.py`` calls :func:`register` with its subparsers when this module is
importable; each command's ``func`` takes the argparse namespace and returns an exit code.
Neither command needs the registry's server packages; ``--push`` talks HTTP (httpx) to
``POST {registry}/api/v1/experts`` with parts ``file`` and ``metadata`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from manager.errors import (
    AuthenticationError,
    ConfigError,
    ConflictError,
    CoralError,
    NotFoundError,
    PermissionDeniedError,
    RegistryError,
    RegistryUnavailableError,
)

__all__ = ["cmd_backbone_hash", "cmd_import", "main", "push_expert", "register"]

_HASH_RE = re.compile(r"^[0-9a-fA-F]{64}$")


def register(subparsers: Any) -> None:
    """Add ``import`` and ``backbone-hash`` to an argparse subparsers object."""
    p = subparsers.add_parser(
        "import",
        help="PEFT adapter (or a library of them) -> CORAL expert files; optionally push them",
        description=(
            "PATH is a PEFT adapter folder (adapter_config.json + adapter_model.safetensors), a library root "
            "(<suite>/<task_slug>/lora-<name>-step<N>/, the reference training's --lora-dir; the highest step per "
            "task is imported, with the instructions of its task_index.json, of --task-index FILE, or else of the "
            "folder names) or an expert file in the CORAL format (validated, then pushed)."
        ),
    )
    p.add_argument("path", help="adapter folder, library root, or .safetensors expert")
    p.add_argument("--out", help="output file (one adapter) or folder (default: ./<adapter>.safetensors, ./coral-experts/ for a library)")
    p.add_argument("--backbone", help="backbone hash (64 hex), or a model file/folder to hash")
    p.add_argument("--instruction", help="task instruction (one adapter)")
    p.add_argument("--task-index", metavar="FILE",
                   help="a library's task index, kept apart from it (the reference's datasets/coral_metas/task_index.json; "
                        "default: PATH/task_index.json, else the instructions are the folder names)")
    p.add_argument("--name", help="expert name (one adapter)")
    p.add_argument("--tag", action="append", default=[], help="tag (repeatable)")
    p.add_argument("--push", action="store_true", help="upload each expert to the registry")
    p.add_argument("--registry", help="registry URL (default: CORAL_REGISTRY_URL)")
    p.add_argument("--token", help="API token with scope write (default: CORAL_TOKEN)")
    p.set_defaults(func=cmd_import)

    h = subparsers.add_parser("backbone-hash", help="content hash of a model (prints the hex digest on the last line)")
    h.add_argument("model", help="a .safetensors file, a sharded folder with *.safetensors.index.json, or a model folder")
    h.set_defaults(func=cmd_backbone_hash)


def cmd_backbone_hash(args: argparse.Namespace) -> int:
    from manager.hashing import backbone_hash, model_files

    files = model_files(args.model)
    print(f"hashing {len(files)} file(s): {', '.join(f.name for f in files[:4])}{' ...' if len(files) > 4 else ''}", file=sys.stderr)
    print(backbone_hash(args.model))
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
    raise ConfigError(f"--backbone {value!r} is neither 64 hex digits nor a model file or folder", field="backbone",
                      fix="Give the hash printed by `coral backbone-hash MODEL`, or the model path itself.")


def cmd_import(args: argparse.Namespace) -> int:
    from manager.expert import save_expert
    from manager.format import validate_expert_file
    from manager.peft import CONFIG_NAME, TASK_INDEX, find_checkpoints, import_library, import_peft

    src = Path(args.path)
    backbone = _backbone(args.backbone)
    written: list[tuple[Path, dict[str, Any]]] = []
    adapter = (src / CONFIG_NAME).is_file()
    library = src.is_dir() and ((src / TASK_INDEX).is_file()
                                or (not adapter and (args.task_index is not None or bool(find_checkpoints(src)))))
    if args.task_index is not None and not library:
        raise ConfigError(f"--task-index names the instructions of a library; {src} is not a library root", field="task_index",
                          fix="Point PATH at the folder holding <suite>/<task_slug>/lora-<name>-step<N>/, or drop --task-index.")
    if library:
        if args.instruction or args.name:
            raise ConfigError("--instruction/--name apply to one adapter; a library's task index names its tasks",
                              field="instruction")
        out = Path(args.out or "coral-experts")
        if args.task_index is None and not (src / TASK_INDEX).is_file():
            print(f"{src} has no {TASK_INDEX}: the instructions are the folder names with '_' as spaces "
                  f"(pass --task-index FILE for the instructions the library was trained with)", file=sys.stderr)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", UserWarning)
            done = import_library(src, out, backbone_hash=backbone, tags=args.tag, task_index=args.task_index)
        for w in caught:
            print(f"coral: warning: {w.message}", file=sys.stderr)
        origin = {"slug": " (instruction from the folder name)", "meta": " (instruction from its meta file)"}
        for task, path in done:
            print(f"{task.expert_name}: {task.checkpoint} -> {path}{origin.get(task.instruction_from, '')}")
            written.append((path, {"task_instruction": task.instruction, "name": task.expert_name,
                                   "tags": [task.suite, f"step{task.step}", *args.tag]}))
    elif adapter:
        expert = import_peft(src, task_instruction=args.instruction, backbone_hash=backbone, name=args.name, tags=args.tag)
        if args.out and args.out.endswith(".safetensors"):
            out_file = Path(args.out)
        else:
            out_file = Path(args.out or ".") / f"{src.resolve().name}.safetensors"
        path = save_expert(expert, out_file)
        m = expert.metadata
        print(f"{src} -> {path} (rank {m.rank}, alpha {m.alpha:g}, {len(expert.lora)} targets, "
              f"{len(expert.full)} saved modules, {path.stat().st_size} bytes)")
        written.append((path, {}))
    elif src.is_file():
        validate_expert_file(src, require=())
        print(f"{src}: a valid CORAL expert")
        written.append((src, {}))
    else:
        raise ConfigError(f"{src} is not an adapter folder, a library root or an expert file", field="path",
                          fix=f"Point at a folder with {CONFIG_NAME}, a library root (<suite>/<task_slug>/lora-<name>-step<N>/), "
                              "or a .safetensors expert.")
    if args.push:
        from manager import constants

        settings = constants.load()
        url = (args.registry or settings.registry_url).rstrip("/")
        token = args.token or settings.token
        for path, meta in written:
            declared = {k: v for k, v in {
                "task_instruction": args.instruction, "backbone_hash": backbone, "name": args.name,
                "tags": list(args.tag) or None, **meta,
            }.items() if v}
            body = push_expert(path, url, token=token, metadata=declared)
            state = "uploaded" if body.get("_created", True) else "already there"
            print(f"{state}: {path.name} -> expert {body.get('id')} sha256 {body.get('sha256')}")
    return 0


def push_expert(path: Path, registry_url: str, *, token: str | None, metadata: dict[str, Any], timeout: float = 600.0) -> dict[str, Any]:
    """Upload one expert file; returns the registry's JSON (``_created`` False for a 200 "already there")."""
    import httpx

    from manager.format import parse_header

    header = parse_header(path).metadata
    declared = dict(metadata)
    if "alpha" not in declared and "alpha" in header:
        declared["alpha"] = float(header["alpha"])
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        with open(path, "rb") as fh:
            res = httpx.post(
                f"{registry_url}/api/v1/experts",
                data={"metadata": json.dumps(declared)},
                files={"file": (path.name, fh, "application/octet-stream")},
                headers=headers,
                timeout=httpx.Timeout(30.0, read=timeout, write=timeout),
            )
    except httpx.HTTPError as exc:
        raise RegistryUnavailableError(f"could not reach the registry at {registry_url}: {exc}") from None
    if res.status_code >= 400:
        try:
            body = res.json()
            detail = f"{body.get('error')}: {body.get('detail')}"
        except ValueError:
            detail = res.text[:500]
        cls: type[RegistryError] = {401: AuthenticationError, 403: PermissionDeniedError, 404: NotFoundError,
                                    409: ConflictError}.get(res.status_code, RegistryError)
        raise cls(f"uploading {path.name} failed: the registry answered {res.status_code} ({detail})",
                  status_code=res.status_code, field="file")
    body = dict(res.json())
    body["_created"] = res.status_code == 201
    return body


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m manager.tools import ...``: the two commands without the registry CLI."""
    parser = argparse.ArgumentParser(prog="coral")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (CoralError, FileNotFoundError) as exc:
        print(f"coral: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
