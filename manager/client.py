"""RegistryClient: typed calls to the CORAL registry over httpx, with retries and verified downloads.

* Settings from :func:`manager.constants.load` (``CORAL_REGISTRY_URL``, ``CORAL_TOKEN`` or
  the config file, ``CORAL_TIMEOUT``, ``CORAL_RETRIES``); arguments override them.
* Retries: one :class:`manager.retry.RetryPolicy` per call (exponential backoff with
  jitter, the server's ``Retry-After`` honoured) on connection errors, timeouts and 5xx,
  never on 4xx (a 4xx will not get better by asking again) nor on 507 (the registry's
  disk is full: asking again only helps once someone freed space). Every request the
  client retries is idempotent: reads, uploads (the same bytes for the same task return
  the existing expert) and evaluation posts (keyed by ``job_id``, generated when absent).
* Error responses (``{"error", "detail", "field"}``) become :mod:`manager.errors`
  classes: 401 AuthenticationError, 403 PermissionDeniedError, 404 NotFoundError,
  409 ConflictError, 502/503/504 after the retries and a registry that cannot be reached
  RegistryUnavailableError, 507 RegistryStorageFullError, anything else RegistryError.
  Each message names the request and says how to fix it.
* Downloads (:meth:`RegistryClient.download`): disk space checked first; bytes go to a
  ``.partial`` file keyed by the sha256 (held under an exclusive ``flock``, so it is this
  process's alone while it writes) and resume with ``Range: bytes=N-`` guarded by
  ``If-Range: "<sha256>"`` after an interruption, within this run (retries) and across
  runs (the partial file survives a killed process). The sha256 is checked before the
  file is renamed into place, so a corrupt or truncated file is never visible
  (IntegrityError, partial deleted). Redirects (presigned URLs) are followed; the hash
  check does not depend on who served the bytes. A progress bar (tqdm) on a terminal only.
  A connection cut or stalled mid-body (``CORAL_TIMEOUT``) resumes from the bytes kept; an
  attempt that moved bytes does not spend the retry budget. A disk that fills up during
  the download raises InsufficientDiskSpaceError at once: the partial file (a prefix of
  the right bytes) is kept for the next pull to resume and is never renamed into place.
* Conditional requests: ``If-None-Match`` on metadata and files (:meth:`revalidate`,
  :meth:`list_experts_conditional`): a 304 moves no body.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import httpx
from filelock import FileLock

from manager import constants
from manager.constants import format_size
from manager.errors import (
    AuthenticationError,
    CacheError,
    ConflictError,
    CoralError,
    InsufficientDiskSpaceError,
    IntegrityError,
    NotFoundError,
    PermissionDeniedError,
    RegistryError,
    RegistryStorageFullError,
    RegistryUnavailableError,
)
from manager.fs import fsync_dir, sha256_file
from manager.retry import RetryPolicy, TryAgain, parse_retry_after

API_PREFIX = "/api/v1"
PAGE_LIMIT = 500
CHUNK = 1024 * 1024
#: Free space kept on top of a download (file systems misbehave when completely full).
DISK_SLACK_BYTES = 16 * 1024 * 1024
#: 5xx worth asking again for: not 501/505 (the server cannot do it at all) nor 507 (its disk is full).
_RETRY_STATUSES = frozenset(range(500, 600)) - {501, 505, 507}
#: What the registry (or a proxy in front of it) answers when it cannot serve now.
_UNAVAILABLE_STATUSES = frozenset({502, 503, 504})
_DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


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


@dataclass(frozen=True)
class Conditional:
    """A conditional GET's outcome: ``not_modified`` (304, no body) or fresh ``data`` with its ``etag``."""

    not_modified: bool
    data: Any
    etag: str | None


class RegistryClient:
    """``RegistryClient(url=None, token=None, *, timeout=None, retries=None)``.

    ``url`` is the registry's base URL (``http://host:8000``; an ``/api/v1`` suffix is
    accepted). Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        url: str | None = None,
        token: str | None = None,
        *,
        timeout: float | None = None,
        retries: int | None = None,
        backoff: float = 0.25,
        max_backoff: float = 8.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        settings = constants.load()
        base = (url or settings.registry_url).rstrip("/")
        if base.endswith(API_PREFIX):
            base = base[: -len(API_PREFIX)]
        if not base.startswith(("http://", "https://")):
            raise RegistryError(f"registry URL {base!r} is not an http(s) URL", field="CORAL_REGISTRY_URL",
                                fix="Set CORAL_REGISTRY_URL (or --registry) to e.g. http://127.0.0.1:8000.")
        self.url = base
        self.api = base + API_PREFIX
        self.token = token if token is not None else settings.token
        self.timeout = float(settings.timeout if timeout is None else timeout)
        self.retries = max(0, int(settings.retries if retries is None else retries))
        self.backoff = backoff
        self.max_backoff = max_backoff
        self.policy = RetryPolicy(retries=self.retries, backoff=backoff, max_backoff=max_backoff)
        headers = {"User-Agent": "coral-pull/0.1 (+manager.client)"}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        # httpx drops Authorization when a redirect leaves the origin (presigned URLs).
        self._http = httpx.Client(
            base_url=self.api,
            headers=headers,
            timeout=httpx.Timeout(self.timeout, connect=min(self.timeout, 10.0)),
            follow_redirects=True,
            transport=transport,
        )
        self.bytes_downloaded = 0  # file bytes received by download() over this client's life
        self.requests_sent = 0

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> RegistryClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ transport
    def _request(
        self,
        method: str,
        path: str,
        *,
        params: Any = None,
        json_body: Any = None,
        headers: Mapping[str, str] | None = None,
        body_factory: Callable[[], dict[str, Any]] | None = None,
        ok: Sequence[int] = (200, 201),
    ) -> httpx.Response:
        """One API call under the retry policy; returns a response whose status is in ``ok`` (or 304)."""

        def attempt(n: int) -> httpx.Response:
            extra = body_factory() if body_factory is not None else {}
            closer = extra.pop("_close", None)
            try:
                self.requests_sent += 1
                resp = self._http.request(method, path, params=params, json=json_body, headers=headers, **extra)
            except httpx.TransportError as exc:
                failure: Exception = exc
                raise TryAgain(f"{type(exc).__name__}: {exc}",
                               final=lambda: self._unavailable(method, path, failure, n)) from None
            finally:
                if closer is not None:
                    closer()
            if resp.status_code in _RETRY_STATUSES:
                raise TryAgain(f"{resp.status_code} from the registry", final=lambda: self._error(method, path, resp),
                               retry_after=parse_retry_after(resp.headers.get("retry-after")))
            if resp.status_code in ok or resp.status_code == 304:
                return resp
            raise self._error(method, path, resp)

        return self.policy.call(attempt)

    def _where(self, path: str) -> str:
        return path if path.startswith(("http://", "https://")) else f"{self.api}{path}"

    def _unavailable(self, method: str, path: str, exc: Exception | None, attempts: int) -> RegistryUnavailableError:
        return RegistryUnavailableError(
            f"{method} {self._where(path)} failed: cannot reach the registry at {self.url} "
            f"({type(exc).__name__}: {exc}) after {attempts} attempt(s)",
            field="CORAL_REGISTRY_URL",
        )

    def _error(self, method: str, path: str, resp: httpx.Response) -> RegistryError:
        try:
            body = resp.json()
        except ValueError:
            body = None
        if isinstance(body, dict) and "error" in body:
            code, detail, fld = str(body.get("error")), str(body.get("detail", "")), body.get("field")
        else:
            code, detail, fld = "http_error", resp.text[:500].strip() or resp.reason_phrase, None
        message = f"{method} {self._where(path)} failed with {resp.status_code} {code}: {detail}"
        # The registry's detail usually ends with its own "How to fix"; do not add a second one.
        fix: str | None = "" if "How to fix" in detail else None
        cls: type[RegistryError] = {
            401: AuthenticationError,
            403: PermissionDeniedError,
            404: NotFoundError,
            409: ConflictError,
            507: RegistryStorageFullError,
        }.get(resp.status_code, RegistryUnavailableError if resp.status_code in _UNAVAILABLE_STATUSES else RegistryError)
        if resp.status_code >= 500 and fix is None and cls is RegistryError:
            fix = "The registry failed; retry later or ask its operator to check the server log."
        err = cls(message, status_code=resp.status_code, field=fld if isinstance(fld, str) else None, fix=fix)
        err.code = code if code != "http_error" else err.code
        return err

    def _json(self, resp: httpx.Response) -> Any:
        try:
            return resp.json()
        except ValueError:
            raise RegistryError(f"{resp.request.method} {resp.request.url} answered {resp.status_code} with a body that is not JSON",
                                status_code=resp.status_code, fix="Check that CORAL_REGISTRY_URL points at a CORAL registry.") from None

    # ------------------------------------------------------------------ health / stats
    def health(self) -> dict[str, Any]:
        resp = self._request("GET", self.url + "/healthz")
        return dict(self._json(resp))

    def stats(self) -> dict[str, Any]:
        return dict(self._json(self._request("GET", "/stats")))

    # ------------------------------------------------------------------ backbones
    def list_backbones(self) -> list[dict[str, Any]]:
        return list(self._paginate("/backbones", {}))

    def get_backbone(self, backbone_hash: str) -> dict[str, Any]:
        return dict(self._json(self._request("GET", f"/backbones/{backbone_hash}")))

    def register_backbone(self, *, hash: str, name: str, architecture: str | None = None, param_count: int | None = None,
                          size_bytes: int | None = None) -> tuple[dict[str, Any], bool]:
        """Register a backbone (scope write). Returns its record and True when new (201), False when already there (200)."""
        body = {"hash": hash, "name": name, "architecture": architecture, "param_count": param_count, "size_bytes": size_bytes}
        resp = self._request("POST", "/backbones", json_body={k: v for k, v in body.items() if v is not None})
        return dict(self._json(resp)), resp.status_code == 201

    # ------------------------------------------------------------------ experts
    def _paginate(self, path: str, params: Mapping[str, Any]) -> Iterator[dict[str, Any]]:
        query: dict[str, Any] = {k: v for k, v in params.items() if v is not None}
        query.setdefault("limit", PAGE_LIMIT)
        while True:
            page = self._json(self._request("GET", path, params=_params(query)))
            yield from page.get("data", [])
            nxt = page.get("next")
            if not nxt:
                return
            query["cursor"] = nxt

    def list_experts(self, **filters: Any) -> Iterator[dict[str, Any]]:
        """Every expert matching the filters, following cursor pages.

        Filters as the API names them: ``backbone_hash``, ``instruction`` (exact, normalized),
        ``q``, ``tag`` (str or list), ``min_success_rate``, ``include_yanked``, ``latest``,
        ``sha256``, ``sort``.
        """
        return self._paginate("/experts", filters)

    def list_experts_page(self, **filters: Any) -> dict[str, Any]:
        """One page of ``GET /experts`` as the API answers it (``data``, ``count``, ``next``); filters as in :meth:`list_experts`."""
        return dict(self._json(self._request("GET", "/experts", params=_params(filters))))

    def list_experts_conditional(self, etag: str | None = None, **filters: Any) -> Conditional:
        """All pages, but first ask with ``If-None-Match``: a 304 returns ``not_modified`` and no data.

        Works against any registry; one that sends no ``ETag`` on lists just always answers 200.
        """
        query: dict[str, Any] = {k: v for k, v in filters.items() if v is not None}
        query.setdefault("limit", PAGE_LIMIT)
        headers = {"If-None-Match": etag} if etag else None
        resp = self._request("GET", "/experts", params=_params(query), headers=headers)
        if resp.status_code == 304:
            return Conditional(True, None, etag)
        page = self._json(resp)
        data = list(page.get("data", []))
        if page.get("next"):
            query["cursor"] = page["next"]
            data.extend(self._paginate("/experts", query))
        return Conditional(False, data, resp.headers.get("etag"))

    def get_expert(self, expert_id: int) -> dict[str, Any]:
        return dict(self._json(self._request("GET", f"/experts/{int(expert_id)}")))

    def find(self, *, instruction: str, backbone_hash: str | None = None, include_yanked: bool = False) -> list[dict[str, Any]]:
        """Experts for exactly this task (compared normalized by the server), newest version first."""
        return list(self.list_experts(instruction=instruction, backbone_hash=backbone_hash,
                                      include_yanked=include_yanked or None, sort="-version"))

    def find_by_sha256(self, sha256: str) -> list[dict[str, Any]]:
        return list(self.list_experts(sha256=sha256, include_yanked=True))

    def push_expert(
        self,
        path: str | os.PathLike[str],
        *,
        task_instruction: str,
        backbone_hash: str,
        alpha: float,
        name: str | None = None,
        tags: Sequence[str] = (),
    ) -> dict[str, Any]:
        """Upload an expert file, streamed from disk (never read whole). Returns the expert record.

        Safe to retry: the registry answers 200 with the existing record for the same bytes.
        """
        p = Path(path)
        if not p.is_file():
            raise NotFoundError(f"expert file {p} does not exist", field="path", fix="Pass the path of a .safetensors expert file.")
        meta: dict[str, Any] = {"task_instruction": task_instruction, "backbone_hash": backbone_hash, "alpha": alpha}
        if name is not None:
            meta["name"] = name
        if tags:
            meta["tags"] = list(tags)
        meta_json = json.dumps(meta)

        def body() -> dict[str, Any]:
            fh = open(p, "rb")  # noqa: SIM115 - closed by _request after the attempt
            return {
                "files": {"file": (p.name, fh, "application/octet-stream")},
                "data": {"metadata": meta_json},
                "_close": fh.close,
            }

        resp = self._request("POST", "/experts", body_factory=body)
        return dict(self._json(resp))

    def upload_expert(self, path: str | os.PathLike[str], metadata: Mapping[str, Any]) -> tuple[dict[str, Any], bool]:
        """Upload an expert file with the API's ``metadata`` part as given (what it leaves out, the registry reads
        from the file header). Returns the record and True when new (201), False when the same bytes were there (200)."""
        p = Path(path)
        meta_json = json.dumps(dict(metadata))

        def body() -> dict[str, Any]:
            fh = open(p, "rb")  # noqa: SIM115 - closed by _request after the attempt
            return {"files": {"file": (p.name, fh, "application/octet-stream")}, "data": {"metadata": meta_json}, "_close": fh.close}

        resp = self._request("POST", "/experts", body_factory=body)
        return dict(self._json(resp)), resp.status_code == 201

    def yank_expert(self, expert_id: int, *, purge: bool = False) -> dict[str, Any]:
        return dict(self._json(self._request("DELETE", f"/experts/{int(expert_id)}", params={"purge": "true"} if purge else None)))

    # ------------------------------------------------------------------ evaluations
    def post_evaluation(self, expert_id: int, payload: Mapping[str, Any]) -> dict[str, Any]:
        """Record an evaluation. A ``job_id`` is added when absent, so retries never duplicate it."""
        body = dict(payload)
        body.setdefault("job_id", f"coral-{uuid.uuid4().hex}")
        return dict(self._json(self._request("POST", f"/experts/{int(expert_id)}/evaluations", json_body=body)))

    def list_evaluations(self, expert_id: int) -> list[dict[str, Any]]:
        return list(self._paginate(f"/experts/{int(expert_id)}/evaluations", {}))

    # ------------------------------------------------------------------ files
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
        _check_disk(partial.parent, size - (partial.stat().st_size if partial.exists() else 0), what=what)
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
            _check_disk(partial.parent, size - have, what=what)
            resumed_from = have
            downloaded, attempts = self._fetch_into(expert_id, sha, size, partial, progress=progress, rate_limit=rate_limit)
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
                        fix="Pull again; if it repeats, the registry's copy is damaged: run `coral fsck` on the server.",
                    )
                with open(partial, "rb") as fh:
                    os.fsync(fh.fileno())
                os.replace(partial, final)
            except OSError as exc:
                if isinstance(exc, CoralError):
                    raise
                raise _disk_error(exc, what=what, partial=partial, size=size) from exc
            _fsync_dir(final.parent)
        return DownloadResult(final, sha, size, downloaded, resumed_from, attempts, verify_s)

    def _fetch_into(self, expert_id: int, sha: str, size: int, partial: Path, *, progress: bool | None,
                    rate_limit: int | None) -> tuple[int, int]:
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
                    if resp.status_code in _RETRY_STATUSES:
                        resp.read()
                        raise TryAgain(f"{resp.status_code} from the registry", final=gave_up(f"{resp.status_code} from the registry"),
                                       retry_after=parse_retry_after(resp.headers.get("retry-after")))
                    if resp.status_code == 416:
                        partial.unlink(missing_ok=True)
                        raise TryAgain("416: the partial file is longer than the blob", final=gave_up("416"), progressed=True)
                    if resp.status_code not in (200, 206):
                        resp.read()
                        raise self._error("GET", path, resp)
                    served = resp.headers.get("x-coral-sha256")
                    if served and served.lower() != sha:
                        raise IntegrityError(f"the registry serves {served} for expert {expert_id}, the catalog says {sha}",
                                             field="sha256", fix="The catalog changed under us: pull again.")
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
                        raise _disk_error(exc, what=what, partial=partial, size=size) from exc
            except httpx.TransportError as exc:
                raise TryAgain(f"{type(exc).__name__}: {exc}", final=gave_up(f"{type(exc).__name__}: {exc}"),
                               progressed=moved[0] > before) from None
            if kept() < size:  # the body ended early without an error: ask for the rest
                raise TryAgain("short body", final=gave_up("the body ended early"), progressed=moved[0] > before)

        try:
            self.policy.call(attempt)
            return moved[0], attempts[0]
        finally:
            if bar is not None:
                bar.close()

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


def _params(query: Mapping[str, Any]) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    for key, value in query.items():
        if value is None:
            continue
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            out.append((key, ("true" if v else "false") if isinstance(v, bool) else str(v)))
    return out


def _range_starts_at(content_range: str | None, start: int) -> bool:
    if not content_range or not content_range.startswith("bytes "):
        return False
    try:
        return int(content_range[6:].split("-", 1)[0]) == start
    except ValueError:
        return False


def _disk_error(exc: OSError, *, what: str, partial: Path, size: int) -> CacheError:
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


def _check_disk(directory: Path, need: int, *, what: str) -> None:
    free = shutil.disk_usage(directory).free
    if need + DISK_SLACK_BYTES > free:
        raise InsufficientDiskSpaceError(
            f"{what} needs {format_size(need)} more on {directory}, which has {format_size(free)} free "
            f"(plus {format_size(DISK_SLACK_BYTES)} kept spare)",
            field="CORAL_CACHE_DIR",
        )


def _fsync_dir(path: Path) -> None:
    # Best effort, as before the helper moved: some filesystems refuse fsync on a directory,
    # and the file itself is already fsynced.
    with contextlib.suppress(OSError):
        fsync_dir(path)


def _progress_bar(total: int, initial: int, progress: bool | None, desc: str) -> Any:
    show = sys.stderr.isatty() if progress is None else progress
    if not show:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a core dependency
        return None
    return tqdm(total=total, initial=initial, unit="B", unit_scale=True, unit_divisor=1024, desc=desc, file=sys.stderr,
                leave=False)


__all__ = ["Conditional", "CoralError", "DownloadResult", "RegistryClient"]
