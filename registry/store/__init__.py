"""Blob stores: content-addressed expert files behind one protocol.

``local.py`` keeps them in a folder (the embedded default); ``s3.py`` in
S3-compatible object stores. :func:`open_store` picks one from
``CORAL_STORAGE_URL``.
"""

from __future__ import annotations

from registry.settings import Settings
from registry.store.base import BlobInfo, BlobStore, BlobWriter, GcReport, is_sha256


def open_store(settings: Settings) -> BlobStore:
    """The store ``settings.storage_url`` names: a folder path, a ``file://`` URL or an ``s3://`` URL."""
    url = settings.storage_url
    if url.startswith("s3://"):
        from importlib import import_module

        # Loaded only for s3:// URLs, so a registry on a local folder never imports the S3 code.
        module = import_module("registry.store.s3")
        store: BlobStore = module.S3BlobStore.from_settings(settings)
        return store
    from registry.store.local import LocalBlobStore

    path = url[len("file://") :] if url.startswith("file://") else url
    return LocalBlobStore(path)


__all__ = ["BlobInfo", "BlobStore", "BlobWriter", "GcReport", "is_sha256", "open_store"]
