"""Finished evaluation results that could not be posted yet, kept on disk until ``coral-eval flush``.

One JSON object per line: ``{"registry", "expert_id", "payload", "queued_at", "last_error"}``.
Only complete results (all episodes run) ever enter the outbox, and each keeps
its deterministic ``job_id``, so posting one twice (a flush racing a retry, a
flush interrupted after the server answered) records it once.

Writers take an exclusive lock on a side file (``filelock``, an flock) and rewrite
the outbox atomically (temp file + rename), so two jobs finishing at once, or a
flush during a job, never lose or tear an entry.

Exactly once, whatever the network does: a post whose answer was lost (a reset
after the registry committed it) is sent again by the client's retries or by
the next flush, and the registry answers the same ``job_id`` with the first
record. A disk too full to rewrite the outbox leaves the old file whole: adding
fails with :class:`~manager.errors.InsufficientDiskSpaceError` (the caller still
holds the result), a flush that cannot drop what it posted keeps those entries,
and the next flush posts them again, harmlessly.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from filelock import FileLock

from manager.errors import CacheError, CoralError, InsufficientDiskSpaceError, RegistryUnavailableError
from manager.fs import atomic_write


def default_outbox() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "coral" / "eval-outbox.jsonl"


@dataclass
class FlushReport:
    posted: int = 0
    kept: int = 0
    errors: list[str] | None = None


class Outbox:
    def __init__(self, path: str | os.PathLike[str] | None = None) -> None:
        self.path = Path(path) if path is not None else default_outbox()
        self.lock_path = self.path.with_name(self.path.name + ".lock")

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with FileLock(self.lock_path, mode=0o644):
            yield

    def _read(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        entries = []
        for line in self.path.read_text().splitlines():
            if line.strip():
                entries.append(json.loads(line))
        return entries

    def _write(self, entries: list[dict[str, Any]]) -> None:
        try:
            atomic_write(self.path, "".join(json.dumps(e, sort_keys=True) + "\n" for e in entries).encode())
        except OSError as exc:  # atomic_write removed its temp file; the outbox is as it was
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise InsufficientDiskSpaceError(
                    f"the evaluation outbox {self.path} could not be rewritten: the disk is full ({exc.strerror}); "
                    "it is unchanged",
                    field="outbox",
                    fix="Free space on that disk, then run `coral-eval flush` (entries already posted are "
                    "recognised by their job_id and recorded once).",
                ) from exc
            raise CacheError(
                f"the evaluation outbox {self.path} could not be rewritten ({exc}); it is unchanged", field="outbox"
            ) from exc

    def entries(self) -> list[dict[str, Any]]:
        with self._locked():
            return self._read()

    def add(self, *, registry: str, expert_id: int, payload: dict[str, Any], error: str) -> None:
        """Queue one complete result (replacing an older entry of the same job_id)."""
        with self._locked():
            entries = [e for e in self._read() if e["payload"].get("job_id") != payload.get("job_id")]
            entries.append(
                {
                    "registry": registry,
                    "expert_id": expert_id,
                    "payload": payload,
                    "queued_at": time.time(),
                    "last_error": error,
                }
            )
            self._write(entries)

    def flush(self, post: Callable[[str, int, dict[str, Any]], Any], *, registry: str | None = None) -> FlushReport:
        """Post every entry (for ``registry``, or all); drop those the registry accepted."""
        report = FlushReport(errors=[])
        assert report.errors is not None
        with self._locked():
            remaining = []
            for entry in self._read():
                if registry is not None and entry["registry"].rstrip("/") != registry.rstrip("/"):
                    remaining.append(entry)
                    continue
                try:
                    post(entry["registry"], int(entry["expert_id"]), entry["payload"])
                except RegistryUnavailableError as exc:
                    entry["last_error"] = str(exc).splitlines()[0]
                    remaining.append(entry)
                    report.kept += 1
                except CoralError as exc:  # a 4xx will not heal by retrying; keep it visible, say why
                    entry["last_error"] = str(exc).splitlines()[0]
                    remaining.append(entry)
                    report.kept += 1
                    report.errors.append(
                        f"expert {entry['expert_id']} job {entry['payload'].get('job_id')}: {entry['last_error']}"
                    )
                else:
                    report.posted += 1
            if remaining:
                self._write(remaining)
            elif self.path.exists():
                self.path.unlink()
        return report
