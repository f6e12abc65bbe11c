"""Filesystem primitives every writer shares: atomic writes, directory fsync, file digests.

Standard library only, so the registry, the robot and the evaluation harness use the
same crash-safe write without pulling numpy or torch.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

__all__ = ["atomic_write", "fsync_dir", "sha256_file"]


def sha256_file(path: str | os.PathLike[str], *, chunk_bytes: int = 4 * 1024 * 1024) -> str:
    """Hex sha256 of a file, read in bounded chunks: the address of an expert everywhere."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(chunk_bytes):
            h.update(chunk)
    return h.hexdigest()


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """fsync a directory so a rename or a new entry in it survives a power cut (raises on failure)."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike[str], data: bytes | Iterable[bytes]) -> Path:
    """Write to a per-process temp file in the target folder, fsync, rename."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=f".{os.getpid()}.tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            for chunk in [data] if isinstance(data, (bytes, bytearray)) else data:
                fh.write(chunk)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        # The original error is the one worth reporting, not a failed clean-up.
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return target
