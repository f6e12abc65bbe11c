"""The local disk under a download: room checked before bytes move, and what a failed write means.

A disk that fills up during a download raises InsufficientDiskSpaceError at once (it is not
retried: the disk will not empty itself); the partial file, a prefix of the right bytes, is
kept for the next pull to resume. Any other write fault is a CacheError naming the file.
"""

from __future__ import annotations

import contextlib
import errno
import shutil
from pathlib import Path

from manager.constants import format_size
from manager.errors import CacheError, InsufficientDiskSpaceError
from manager.fs import fsync_dir

#: Free space kept on top of a download (file systems misbehave when completely full).
DISK_SLACK_BYTES = 16 * 1024 * 1024
_DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


def check_disk(directory: Path, need: int, *, what: str) -> None:
    """InsufficientDiskSpaceError unless ``directory``'s disk has ``need`` bytes free (plus the slack)."""
    free = shutil.disk_usage(directory).free
    if need + DISK_SLACK_BYTES > free:
        raise InsufficientDiskSpaceError(
            f"{what} needs {format_size(need)} more on {directory}, which has {format_size(free)} free "
            f"(plus {format_size(DISK_SLACK_BYTES)} kept spare)",
            field="CORAL_CACHE_DIR",
        )


def disk_error(exc: OSError, *, what: str, partial: Path, size: int) -> CacheError:
    """A write of the download failed: a full disk (InsufficientDiskSpaceError) or another disk fault."""
    have = partial.stat().st_size if partial.exists() else 0
    if exc.errno in _DISK_FULL_ERRNOS:
        free = shutil.disk_usage(partial.parent).free
        return InsufficientDiskSpaceError(
            f"{what}: the disk holding {partial.parent} filled up during the download ({exc.strerror}); "
            f"{have} of {size} bytes are kept in {partial} (never used until complete and verified), "
            f"{format_size(free)} free",
            field="CORAL_CACHE_DIR",
            fix="Free space on that disk, then pull again: it resumes from the kept bytes "
            "(`coral-pull prune` evicts unused experts, `coral-pull rm SHA` also drops this partial file).",
        )
    return CacheError(
        f"{what}: writing {partial} failed ({exc.strerror or exc}); {have} of {size} bytes are kept there",
        field="CORAL_CACHE_DIR",
        fix="Check the disk (`dmesg`), then pull again; `coral-pull verify --repair` drops anything damaged.",
    )


def fsync_dir_quietly(path: Path) -> None:
    # Best effort, as before the helper moved: some filesystems refuse fsync on a directory,
    # and the file itself is already fsynced.
    with contextlib.suppress(OSError):
        fsync_dir(path)


__all__ = ["DISK_SLACK_BYTES", "check_disk", "disk_error", "fsync_dir_quietly"]
