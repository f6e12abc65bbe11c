"""One call to the registry: settings, the HTTP connection pool, the retry policy and the answer checked.

* Settings from :func:`manager.constants.load` (``CORAL_REGISTRY_URL``, ``CORAL_TOKEN`` or
  the config file, ``CORAL_TIMEOUT``, ``CORAL_RETRIES``); arguments override them.
* Retries: one :class:`manager.retry.RetryPolicy` per call (exponential backoff with
  jitter, the server's ``Retry-After`` honoured) on what :mod:`manager.client.statuses`
  deems worth another attempt. Every request the client retries is idempotent: reads,
  uploads (the same bytes for the same task return the existing expert) and evaluation
  posts (keyed by ``job_id``, generated when absent).
* A registry that cannot be reached becomes RegistryUnavailableError, a refusal the error
  :func:`manager.client.statuses.error_for` names, a body that is not JSON RegistryError.
* Lists come in cursor pages (:meth:`RegistryTransport._paginate` follows them).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import httpx

from manager import constants
from manager.client.statuses import RETRY_STATUSES, error_for
from manager.errors import RegistryError, RegistryUnavailableError
from manager.retry import RetryPolicy, TryAgain, parse_retry_after

API_PREFIX = "/api/v1"
PAGE_LIMIT = 500


class RegistryTransport:
    """The connection to one registry (``url``, ``token``, ``timeout``, ``retries``) and its one way to call it."""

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
            raise RegistryError(
                f"registry URL {base!r} is not an http(s) URL",
                field="CORAL_REGISTRY_URL",
                fix="Set CORAL_REGISTRY_URL (or --registry) to e.g. http://127.0.0.1:8000.",
            )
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

    def close(self) -> None:
        self._http.close()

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
                raise TryAgain(
                    f"{type(exc).__name__}: {exc}", final=lambda: self._unavailable(method, path, failure, n)
                ) from None
            finally:
                if closer is not None:
                    closer()
            if resp.status_code in RETRY_STATUSES:
                raise TryAgain(
                    f"{resp.status_code} from the registry",
                    final=lambda: self._error(method, path, resp),
                    retry_after=parse_retry_after(resp.headers.get("retry-after")),
                )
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
        return error_for(f"{method} {self._where(path)}", resp)

    def _json(self, resp: httpx.Response) -> Any:
        try:
            return resp.json()
        except ValueError:
            raise RegistryError(
                f"{resp.request.method} {resp.request.url} answered {resp.status_code} with a body that is not JSON",
                status_code=resp.status_code,
                fix="Check that CORAL_REGISTRY_URL points at a CORAL registry.",
            ) from None

    def _paginate(self, path: str, params: Mapping[str, Any]) -> Iterator[dict[str, Any]]:
        query: dict[str, Any] = {k: v for k, v in params.items() if v is not None}
        query.setdefault("limit", PAGE_LIMIT)
        while True:
            page = self._json(self._request("GET", path, params=query_params(query)))
            yield from page.get("data", [])
            nxt = page.get("next")
            if not nxt:
                return
            query["cursor"] = nxt


def query_params(query: Mapping[str, Any]) -> list[tuple[str, str]]:
    """A query as httpx sends it: None left out, a list repeated, booleans as ``true``/``false``."""
    out: list[tuple[str, str]] = []
    for key, value in query.items():
        if value is None:
            continue
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            out.append((key, ("true" if v else "false") if isinstance(v, bool) else str(v)))
    return out


__all__ = ["API_PREFIX", "PAGE_LIMIT", "RegistryTransport", "query_params"]
