"""Downloading expert files: verified, resumable, one writer per file.

:meth:`Downloads.download`: disk space checked first; bytes go to a ``.partial`` file keyed by
the sha256 (held under an exclusive ``flock``, so it is this process's alone while it writes)
and resume with ``Range: bytes=N-`` guarded by ``If-Range: "<sha256>"`` after an interruption,
within this run (retries) and across runs (the partial file survives a killed process). The
sha256 is checked before the file is renamed into place, so a corrupt or truncated file is
never visible (IntegrityError, partial deleted). Redirects (presigned URLs) are followed; the
hash check does not depend on who served the bytes. A progress bar (tqdm) on a terminal only.
A connection cut or stalled mid-body (``CORAL_TIMEOUT``) resumes from the bytes kept; an
attempt that moved bytes does not spend the retry budget. A disk that fills up is
:mod:`manager.client.disk`'s to report.

:meth:`Downloads.revalidate` asks with ``If-None-Match``: a 304 moves no body.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import httpx
from filelock import FileLock

from manager.client.disk import check_disk, disk_error, fsync_dir_quietly
from manager.client.routes import RegistryRoutes
from manager.client.statuses import RETRY_STATUSES
from manager.constants import format_size
from manager.errors import CoralError, IntegrityError, RegistryUnavailableError
from manager.fs import sha256_file
from manager.retry import TryAgain, parse_retry_after


@dataclass(frozen=True)
class DownloadResult:
    """Where a file landed and how many bytes this call moved over the network."""

    path: Path
    sha256: str
    size: int
    downloaded_bytes: int
    resumed_from: int
    attempts: int
    verify_seconds: float = 0.0


class Downloads(RegistryRoutes):
    """Expert files: revalidation and verified, resumable downloads (an ``int`` expert is looked up first)."""

    def revalidate(self, expert: Mapping[str, Any] | int, sha256: str | None = None) -> bool:
        """True when the registry confirms (304, no body) that our copy with ``sha256`` is current."""
        expert_id = int(expert) if isinstance(expert, int) else int(expert["id"])
        sha = sha256 or (None if isinstance(expert, int) else str(expert["sha256"]))
        if not sha:
            raise IntegrityError("revalidate needs the sha256 of the local copy", field="sha256")
        resp = self._request("HEAD", f"/experts/{expert_id}/file", headers={"If-None-Match": f'"{sha}"'})
        return resp.status_code == 304

    def download(
        self,
        expert: Mapping[str, Any] | int,
        dest_dir: str | os.PathLike[str],
        *,
        filename: str | None = None,
        partial_path: str | os.PathLike[str] | None = None,
        progress: bool | None = None,
        rate_limit: int | None = None,
    ) -> DownloadResult:
        """Download an expert's file into ``dest_dir`` (as ``filename``, default the sha256), verified.

        Resumes a ``.partial`` left by an earlier attempt or run (``partial_path``, default
        ``dest_dir/.<sha256>.partial``). ``progress``: None = a bar on a terminal only.
        ``rate_limit``: bytes per second (weak links; also what lets tests interrupt a pull).
        """
        record = self.get_expert(expert) if isinstance(expert, int) else dict(expert)
        sha = str(record["sha256"]).lower()
        size = int(record["size_bytes"])
        expert_id = int(record["id"])
        dest_dir = Path(dest_dir)
        dest_dir.mkdir(parents=True, exist_ok=True)
        final = dest_dir / (filename or sha)
        partial = Path(partial_path) if partial_path is not None else dest_dir / f".{sha}.partial"
        partial.parent.mkdir(parents=True, exist_ok=True)

        if final.exists() and final.stat().st_size == size and sha256_file(final) == sha:
            return DownloadResult(final, sha, size, 0, 0, 0)

        what = f"expert {expert_id} ({format_size(size)})"
        check_disk(partial.parent, size - (partial.stat().st_size if partial.exists() else 0), what=what)
        # The lock file stays (empty): unlinking a lock file others may be waiting on lets
        # two writers in at once (filelock's Unix lock leaves it in place).
        with FileLock(partial.with_name(partial.name + ".lock"), mode=0o644):
            # One writer per partial; a second process waits here.
            if final.exists() and final.stat().st_size == size and sha256_file(final) == sha:
                return DownloadResult(final, sha, size, 0, 0, 0)
            have = partial.stat().st_size if partial.exists() else 0
            if have > size:
                partial.unlink()
                have = 0
            check_disk(partial.parent, size - have, what=what)
            resumed_from = have
            downloaded, attempts = self._fetch_into(
                expert_id, sha, size, partial, progress=progress, rate_limit=rate_limit
            )
            tv = time.perf_counter()
            try:
                actual = sha256_file(partial)
                verify_s = time.perf_counter() - tv
                got = partial.stat().st_size
                if actual != sha or got != size:
                    partial.unlink()
                    raise IntegrityError(
                        f"expert {expert_id}'s download hashes to {actual} ({got} bytes), not {sha} ({size} bytes); "
                        "the partial file was deleted",
                        field="sha256",
                        fix="Pull again; if it repeats, the registry's copy is damaged: "
                        "run `coral fsck` on the server.",
                    )
                with open(partial, "rb") as fh:
                    os.fsync(fh.fileno())
                os.replace(partial, final)
            except OSError as exc:
                if isinstance(exc, CoralError):
                    raise
                raise disk_error(exc, what=what, partial=partial, size=size) from exc
            fsync_dir_quietly(final.parent)
        return DownloadResult(final, sha, size, downloaded, resumed_from, attempts, verify_s)

    def _fetch_into(
        self, expert_id: int, sha: str, size: int, partial: Path, *, progress: bool | None, rate_limit: int | None
    ) -> tuple[int, int]:
        """Append the missing bytes to ``partial`` under the retry policy. Returns (bytes moved, attempts)."""
        path = f"/experts/{expert_id}/file"
        what = f"expert {expert_id} ({format_size(size)})"
        moved = [0]  # bytes written to disk, updated chunk by chunk (an error mid-body keeps the count)
        attempts = [0]
        bar = _progress_bar(size, partial.stat().st_size if partial.exists() else 0, progress, f"expert {expert_id}")

        def kept() -> int:
            return partial.stat().st_size if partial.exists() else 0

        def gave_up(reason: str) -> Callable[[], BaseException]:
            return lambda: RegistryUnavailableError(
                f"downloading expert {expert_id} from {self.url} failed after {attempts[0]} attempt(s) "
                f"({reason}); {kept()} of {size} bytes are kept in {partial} and the next pull resumes from there",
            )

        def attempt(_n: int) -> None:
            have = kept()
            if have >= size:
                return
            attempts[0] += 1
            before = moved[0]
            headers = {"Accept-Encoding": "identity"}
            if have:
                # If-Range: resume only if the server still serves these very bytes.
                headers.update({"Range": f"bytes={have}-", "If-Range": f'"{sha}"'})
            try:
                self.requests_sent += 1
                with self._http.stream("GET", path, headers=headers) as resp:
                    self._check_response(resp, path, expert_id, sha, partial, gave_up)
                    self._write_body(resp, partial, have, size, bar, rate_limit, moved, what)
            except httpx.TransportError as exc:
                raise TryAgain(
                    f"{type(exc).__name__}: {exc}",
                    final=gave_up(f"{type(exc).__name__}: {exc}"),
                    progressed=moved[0] > before,
                ) from None
            if kept() < size:  # the body ended early without an error: ask for the rest
                raise TryAgain("short body", final=gave_up("the body ended early"), progressed=moved[0] > before)

        try:
            self.policy.call(attempt)
            return moved[0], attempts[0]
        finally:
            if bar is not None:
                bar.close()

    def _check_response(
        self,
        resp: httpx.Response,
        path: str,
        expert_id: int,
        sha: str,
        partial: Path,
        gave_up: Callable[[str], Callable[[], BaseException]],
    ) -> None:
        """Raise what a status or a served sha256 other than ours means (retry, restart, or stop)."""
        if resp.status_code in RETRY_STATUSES:
            resp.read()
            raise TryAgain(
                f"{resp.status_code} from the registry",
                final=gave_up(f"{resp.status_code} from the registry"),
                retry_after=parse_retry_after(resp.headers.get("retry-after")),
            )
        if resp.status_code == 416:
            partial.unlink(missing_ok=True)
            raise TryAgain("416: the partial file is longer than the blob", final=gave_up("416"), progressed=True)
        if resp.status_code not in (200, 206):
            resp.read()
            raise self._error("GET", path, resp)
        served = resp.headers.get("x-coral-sha256")
        if served and served.lower() != sha:
            raise IntegrityError(
                f"the registry serves {served} for expert {expert_id}, the catalog says {sha}",
                field="sha256",
                fix="The catalog changed under us: pull again.",
            )

    def _write_body(
        self,
        resp: httpx.Response,
        partial: Path,
        have: int,
        size: int,
        bar: Any,
        rate_limit: int | None,
        moved: list[int],
        what: str,
    ) -> None:
        """Append the body to ``partial`` when it continues the bytes kept, else write it from the start."""
        mode = "ab"
        if resp.status_code == 200 or not _range_starts_at(resp.headers.get("content-range"), have):
            mode = "wb"  # full body (range ignored, If-Range failed, or a redirect target without ranges)
            if bar is not None:
                bar.reset(total=size)
        try:
            with open(partial, mode) as out:
                self._copy(resp, out, bar, rate_limit, moved)
                out.flush()
        except OSError as exc:
            # Not retried: the disk will not empty itself. The partial is a prefix of the right
            # bytes (written in order), kept for the next pull.
            raise disk_error(exc, what=what, partial=partial, size=size) from exc

    def _copy(self, resp: httpx.Response, out: IO[bytes], bar: Any, rate_limit: int | None, moved: list[int]) -> None:
        start = moved[0]
        t0 = time.monotonic()
        # iter_raw() without a size hands over bytes as they arrive, so a cut connection
        # loses nothing that reached us.
        for chunk in resp.iter_raw():
            out.write(chunk)
            moved[0] += len(chunk)
            self.bytes_downloaded += len(chunk)
            if bar is not None:
                bar.update(len(chunk))
            if rate_limit:
                ahead = (moved[0] - start) / rate_limit - (time.monotonic() - t0)
                if ahead > 0:
                    out.flush()  # what is on disk survives a kill; the next pull resumes from it
                    time.sleep(ahead)


def _range_starts_at(content_range: str | None, start: int) -> bool:
    if not content_range or not content_range.startswith("bytes "):
        return False
    try:
        return int(content_range[6:].split("-", 1)[0]) == start
    except ValueError:
        return False


def _progress_bar(total: int, initial: int, progress: bool | None, desc: str) -> Any:
    show = sys.stderr.isatty() if progress is None else progress
    if not show:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a core dependency
        return None
    return tqdm(
        total=total,
        initial=initial,
        unit="B",
        unit_scale=True,
        unit_divisor=1024,
        desc=desc,
        file=sys.stderr,
        leave=False,
    )


__all__ = ["DownloadResult", "Downloads"]
