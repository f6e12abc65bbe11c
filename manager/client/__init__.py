"""RegistryClient: typed calls to the CORAL registry over httpx, with retries and verified downloads.

``from manager.client import RegistryClient``. One class, assembled from one module per seam:

* :mod:`~manager.client.transport`: settings (``CORAL_REGISTRY_URL``, ``CORAL_TOKEN`` or the
  config file, ``CORAL_TIMEOUT``, ``CORAL_RETRIES``; arguments override them), the connection
  pool, one call under :class:`manager.retry.RetryPolicy`, cursor pages;
* :mod:`~manager.client.statuses`: which answers are retried (connection errors, timeouts,
  5xx; never 4xx nor 507) and the :mod:`manager.errors` class each refusal becomes, its
  message naming the request and saying how to fix it;
* :mod:`~manager.client.routes`: the JSON routes (health, stats, backbones, experts,
  evaluations), conditional lists (``If-None-Match``: a 304 moves no body);
* :mod:`~manager.client.uploads`: expert files streamed up, safe to retry;
* :mod:`~manager.client.downloads`: expert files down, verified by sha256 before they are
  renamed into place, resumed (``Range`` + ``If-Range``) within a run and across runs;
* :mod:`~manager.client.disk`: free space checked first, a disk that fills up mid-download
  reported at once with the partial file kept for the next pull.

Every request the client retries is idempotent: reads, uploads (the same bytes for the same
task return the existing expert) and evaluation posts (keyed by ``job_id``, generated when absent).
"""

from __future__ import annotations

from manager.client.disk import DISK_SLACK_BYTES as DISK_SLACK_BYTES
from manager.client.downloads import DownloadResult, Downloads
from manager.client.routes import Conditional
from manager.client.transport import API_PREFIX as API_PREFIX
from manager.client.transport import PAGE_LIMIT as PAGE_LIMIT
from manager.client.uploads import Uploads
from manager.errors import CoralError


class RegistryClient(Uploads, Downloads):
    """``RegistryClient(url=None, token=None, *, timeout=None, retries=None)``.

    ``url`` is the registry's base URL (``http://host:8000``; an ``/api/v1`` suffix is
    accepted). Use as a context manager, or call :meth:`close`.
    """

    def __enter__(self) -> RegistryClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["Conditional", "CoralError", "DownloadResult", "RegistryClient"]
