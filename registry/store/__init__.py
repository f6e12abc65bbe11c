"""Blob stores: content-addressed expert files behind one protocol.

``local.py`` keeps them in a folder (the embedded default); issue 7 adds
``s3.py`` for S3-compatible object stores. :func:`open_store` picks one from
``CORAL_STORAGE_URL``.
"""

from __future__ import annotations

from registry.settings import Settings
from registry.store.base import BlobInfo, BlobStore, BlobWriter, GcReport, is_sha256


def open_store(settings: Settings) -> BlobStore:
    """The store ``settings.storage_url`` names: a folder path or ``file://`` URL (``s3://`` in issue 7)."""
    url = settings.storage_url
    if url.startswith("s3://"):
        from importlib import import_module

        # Issue 7 provides registry/store/s3.py with S3BlobStore.from_settings(settings).
        module = import_module("registry.store.s3")
        store: BlobStore = module.S3BlobStore.from_settings(settings)
        return store
    from registry.store.local import LocalBlobStore

    path = url[len("file://") :] if url.startswith("file://") else url
    return LocalBlobStore(path)


__all__ = ["BlobInfo", "BlobStore", "BlobWriter", "GcReport", "is_sha256", "open_store"]
